"""The maps an agent trains and is tested on: cohort patients (leave-one-out) or synthetic blob maps."""

from __future__ import annotations

from ..anatomy.grid import OccupancyGrid
from ..anatomy.synthetic import synthetic_map
from .config import TrainConfig


def training_maps(config: TrainConfig) -> list[OccupancyGrid]:
    """The training maps, each at every diameter of ``catheter_diameters_mm`` when it is set."""
    if config.map_source == "synthetic":
        maps = [synthetic_map(tuple(config.synthetic_shape), config.synthetic_seed + i)
                for i in range(config.synthetic_maps)]
    else:
        maps = _cohort_maps(config, config.train_patients)
    if config.catheter_diameters_mm is None:
        return maps
    return [grid.with_catheter_radius(diameter / 2.0) for grid in maps for diameter in config.catheter_diameters_mm]


def holdout_maps(config: TrainConfig, root=None) -> list[OccupancyGrid]:
    """Maps never trained on: the held-out patient, or fresh synthetic maps. ``root``: the cohort's
    folder (default the cached cohort, ``anatomy.cohort``)."""
    if config.map_source == "synthetic":
        return [synthetic_map(tuple(config.synthetic_shape), config.synthetic_seed + 10_000 + i) for i in range(3)]
    if config.holdout_patient is None:
        return []
    return _cohort_maps(config, (config.holdout_patient,), root)


def _cohort_maps(config: TrainConfig, patients, root=None) -> list[OccupancyGrid]:
    from ..anatomy import cohort

    grids = [cohort.get_grid(pid, config.cohort_resolution, spacing_mm=config.grid_spacing_mm, root=root)
             for pid in patients]
    return grids if config.env.ndim == 3 else [cohort.map2d_through_target(g) for g in grids]


def describe_maps(config: TrainConfig) -> list[dict]:
    if config.map_source == "synthetic":
        maps = [{"source": "synthetic", "seed": config.synthetic_seed + i, "shape": list(config.synthetic_shape)}
                for i in range(config.synthetic_maps)]
    else:
        maps = [{"source": "cohort", "patient": pid, "resolution": config.cohort_resolution,
                 "spacing_mm": config.grid_spacing_mm, "map": "3D grid" if config.env.ndim == 3 else
                 "coronal slice through the target"} for pid in config.train_patients]
    if config.catheter_diameters_mm is None:
        return maps
    return [{**row, "catheter_diameter_mm": diameter} for row in maps for diameter in config.catheter_diameters_mm]
