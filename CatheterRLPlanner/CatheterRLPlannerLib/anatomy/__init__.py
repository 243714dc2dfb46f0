"""Stage 1 of the pipeline: anatomy (T1, ToF, CST, targets) to occupancy grids."""

from .geometry import ImageGeometry
from .grid import GridConfig, OccupancyGrid, TargetSpec, build_grid, load_grid, parse_target, save_grid

__all__ = ["GridConfig", "ImageGeometry", "OccupancyGrid", "TargetSpec", "build_grid", "load_grid",
           "parse_target", "save_grid"]
