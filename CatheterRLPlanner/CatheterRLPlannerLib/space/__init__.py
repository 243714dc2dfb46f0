"""The grid as a planning space: the grid graph, polyline sampling, and the one validity checker."""
