"""The maps an agent trains and is tested on: cohort patients (leave-one-out) or synthetic blob maps."""

from __future__ import annotations

import numpy as np

from ..anatomy.grid import OccupancyGrid, assemble_grid
from .config import TrainConfig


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


def training_maps(config: TrainConfig) -> list[OccupancyGrid]:
    if config.map_source == "synthetic":
        return [synthetic_map(tuple(config.synthetic_shape), config.synthetic_seed + i)
                for i in range(config.synthetic_maps)]
    return _cohort_maps(config, config.train_patients)


def holdout_maps(config: TrainConfig) -> list[OccupancyGrid]:
    """Maps never trained on: the held-out patient, or fresh synthetic maps."""
    if config.map_source == "synthetic":
        return [synthetic_map(tuple(config.synthetic_shape), config.synthetic_seed + 10_000 + i) for i in range(3)]
    if config.holdout_patient is None:
        return []
    return _cohort_maps(config, (config.holdout_patient,))


def _cohort_maps(config: TrainConfig, patients) -> list[OccupancyGrid]:
    from ..anatomy import cohort

    grids = [cohort.get_grid(pid, config.cohort_resolution, spacing_mm=config.grid_spacing_mm) for pid in patients]
    return grids if config.env.ndim == 3 else [cohort.map2d_through_target(g) for g in grids]


def describe_maps(config: TrainConfig) -> list[dict]:
    if config.map_source == "synthetic":
        return [{"source": "synthetic", "seed": config.synthetic_seed + i, "shape": list(config.synthetic_shape)}
                for i in range(config.synthetic_maps)]
    return [{"source": "cohort", "patient": pid, "resolution": config.cohort_resolution,
             "spacing_mm": config.grid_spacing_mm, "map": "3D grid" if config.env.ndim == 3 else
             "coronal slice through the target"} for pid in config.train_patients]
