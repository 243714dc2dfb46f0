"""CatheterRLPlanner core library: steerable-catheter path planning for keyhole neurosurgery.

Pure Python (numpy, scipy, SimpleITK, vtk, torch); it never imports slicer, qt or ctk, so the same
code runs inside 3D Slicer, from the command line and in tests.
"""

__version__ = "0.1.0"
