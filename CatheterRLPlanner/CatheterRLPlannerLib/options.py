"""Named choices the front ends offer, kept apart from the code that implements them so that the
command line can list them (and answer ``--help``) without importing numpy, scipy or torch."""

# The waypoint-to-curve conversions of :mod:`.trajectory` (cell paths of A*, RRT* and grid GA3C).
CONVERSIONS = ("corridor", "interpolating")
DEFAULT_CONVERSION = "corridor"
