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


def two_wall_maze(rng: np.random.Generator, catheter_radius_mm: float = 1.0
                  ) -> tuple[OccupancyGrid, tuple[int, int], tuple[int, int]]:
    """A 2D map of 220 x 120 mm (2 mm cells) crossed by two vessel walls whose gaps lie on opposite
    sides, and an entry and a target cell on either side of both: no single arc passes, and the
    catheter must bend one way through the first gap and back through the second (two bends).

    Returns (grid, entry cell, target cell); every draw comes from ``rng``, in a fixed order.
    """
    vessels = np.zeros((110, 60), bool)
    sides = rng.permutation(2)
    for wall, row in enumerate(np.array([20, 90]) + rng.integers(-4, 5, 2)):
        width = int(rng.integers(7, 11))
        column = int(rng.integers(4, 10)) if sides[wall] == 0 else int(rng.integers(50 - width, 56 - width))
        vessels[row:row + 2, :] = True
        vessels[row:row + 2, column:column + width] = False
    matrix = np.zeros((4, 3))
    matrix[0, 0] = matrix[1, 1] = 2.0
    matrix[3, 2] = 1.0
    empty = np.zeros_like(vessels)
    grid = assemble_grid({"outside_brain": empty, "vessels": vessels, "cst": empty}, None, matrix,
                         catheter_radius_mm, {}, entry_min_height_mm=None)
    return grid, (3, int(rng.integers(20, 40))), (106, int(rng.integers(20, 40)))

