"""Synthetic maps: random round obstacles around a central target region, for fast tests and training checks."""

from __future__ import annotations

import numpy as np

from .grid import OccupancyGrid, assemble_grid


def synthetic_map(shape: tuple[int, ...], seed: int, obstacle_fraction: float = 0.18,
                  catheter_radius_mm: float = 0.0) -> OccupancyGrid:
    """A random map of round obstacles (1 mm voxels) with a central target region, for fast tests."""
    rng = np.random.default_rng(seed)
    ndim = len(shape)
    occupied = np.zeros(shape, dtype=bool)
    grid_index = np.indices(shape).reshape(ndim, -1).T
    while occupied.mean() < obstacle_fraction:
        centre = rng.uniform(0, np.asarray(shape))
        radius = rng.uniform(1.0, max(1.5, min(shape) / 8))
        occupied |= (np.linalg.norm(grid_index - centre, axis=1) <= radius).reshape(shape)
    target = (np.linalg.norm((grid_index - (np.asarray(shape) - 1) / 2) / np.asarray(shape), axis=1) < 0.2
              ).reshape(shape)
    matrix = np.zeros((4, ndim + 1))
    matrix[:ndim, :ndim] = np.eye(ndim)
    matrix[3, ndim] = 1.0
    empty = np.zeros(shape, dtype=bool)
    return assemble_grid({"outside_brain": empty, "vessels": occupied, "cst": empty}, target, matrix,
                         catheter_radius_mm, {"synthetic_seed": int(seed)}, entry_min_height_mm=None)
