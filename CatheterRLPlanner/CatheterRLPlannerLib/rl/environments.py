"""The environment of a config's action space: cell moves (:mod:`.grid_env`) or steering (:mod:`.steer_env`,
:mod:`.ramped_env`)."""

from __future__ import annotations

from typing import Sequence

from ..anatomy.grid import OccupancyGrid
from .env_base import EnvConfig
from .grid_env import BatchedCatheterEnv
from .ramped_env import RampedSteeringEnv
from .steer_env import SteeringCatheterEnv


def env_class(config: EnvConfig):
    """The batched environment class of the config's action space: cell moves, or steering whose
    curvature jumps or (with a rate range) ramps."""
    if config.action_space == "steer":
        return SteeringCatheterEnv if config.curvature_rate_range_per_mm2 is None else RampedSteeringEnv
    return BatchedCatheterEnv


def make_env(grids: Sequence[OccupancyGrid], n_envs: int, config: EnvConfig, seed: int | Sequence[int] = 0,
             auto_reset: bool = True, regions: bool = True):
    """The batched environment of the config's action space."""
    return env_class(config)(grids, n_envs, config, seed=seed, auto_reset=auto_reset, regions=regions)


def state_specs(config: EnvConfig) -> dict:
    """Per-environment state arrays (name -> (trailing shape, dtype)) of the config's environment."""
    return env_class(config).STATE_SPECS
