"""Stage 1 of the pipeline: anatomy (T1, ToF, CST, targets) to occupancy grids."""

from .geometry import ImageGeometry
from .build import GridConfig, TargetSpec, build_grid, parse_target
from .grid import OccupancyGrid
from .grid_io import load_grid, save_grid

__all__ = ["GridConfig", "ImageGeometry", "OccupancyGrid", "TargetSpec", "build_grid", "load_grid",
           "parse_target", "save_grid"]
