"""Single-environment gymnasium wrappers: ``CatheterRLPlanner/Catheter2D-v0`` and ``Catheter3D-v0``.

    import gymnasium as gym
    env = gym.make("CatheterRLPlannerLib.rl:CatheterRLPlanner/Catheter2D-v0")  # cohort patients 1-6, 2 mm maps
    import CatheterRLPlannerLib.rl                                     # or import once, then use the bare id:
    env = gym.make("CatheterRLPlanner/Catheter3D-v0", grids=[grid])   # your own maps

The wrapper runs one batched environment (:func:`~CatheterRLPlannerLib.rl.environments.make_env`: cell moves, or
the steering action space with ``action_space="steer"``) without auto-reset,
so an environment seeded with s gives exactly the episodes of batch member i seeded with s.
Observations are a dict: ``patch`` (egocentric patch or paper frame), ``vector`` and
``action_mask`` (int8 0/1), as Stable-Baselines3's and RLlib's masking wrappers expect.
"""

from __future__ import annotations

from typing import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..anatomy.grid import OccupancyGrid
from .env_base import EnvConfig
from .environments import make_env

ENV_IDS = {2: "CatheterRLPlanner/Catheter2D-v0", 3: "CatheterRLPlanner/Catheter3D-v0"}
DEFAULT_TRAINING_PATIENTS = (1, 2, 3, 4, 5, 6)


def default_training_maps(ndim: int, patient_ids: Sequence[int] = DEFAULT_TRAINING_PATIENTS,
                          resolution: str = "reduced", spacing_mm: float = 2.0) -> list[OccupancyGrid]:
    """The cohort's training maps (patient 7 held out): 3D grids, or their coronal slice through the target."""
    from ..anatomy import cohort

    grids = [cohort.get_grid(pid, resolution, spacing_mm=spacing_mm) for pid in patient_ids]
    return grids if ndim == 3 else [cohort.map2d_through_target(g) for g in grids]


class CatheterEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, grids: Sequence[OccupancyGrid] | None = None, config: EnvConfig | None = None, ndim: int = 2,
                 **config_overrides):
        if config is None:
            config = EnvConfig(ndim=ndim, **config_overrides)
        self.grids = list(grids) if grids is not None else default_training_maps(config.ndim)
        self._env = make_env(self.grids, 1, config, seed=0, auto_reset=False)
        config = self._env.config
        self.config = config
        self.action_space = spaces.Discrete(self._env.action_count)
        self.observation_space = spaces.Dict({
            "patch": spaces.Box(0.0, 1.0, self._env.patch_shape, np.float32),
            # Direction components and the one-hot lie in [-1, 1]; the distance (per 100 mm) below the diagonal.
            "vector": spaces.Box(-1.0, max(1.0, self._env.max_distance_per_100mm), (config.vector_size,), np.float32),
            "action_mask": spaces.Box(0, 1, (self._env.action_count,), np.int8),
        })
        self._needs_reset = True

    def _observation(self) -> dict:
        observation = self._env.observation()
        return {"patch": observation["patch"][0].copy(), "vector": observation["vector"][0].copy(),
                "action_mask": observation["action_mask"][0].astype(np.int8)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # Without a seed the environment's own stream continues, exactly as a batch member's does.
        self._env.reset(seed=[seed] if seed is not None else None)
        self._needs_reset = False
        return self._observation(), {}

    def step(self, action):
        _, reward, terminated, truncated, info = self._env.step(np.array([int(action)]))
        done = bool(terminated[0] or truncated[0])
        self._needs_reset = done
        extra = {"episode_success": bool(info["episode_success"][0])} if done else {}
        return self._observation(), float(reward[0]), bool(terminated[0]), bool(truncated[0]), extra

    def action_masks(self) -> np.ndarray:
        """For sb3-contrib's MaskablePPO."""
        return self._env.action_mask[0].copy()


class Catheter2DEnv(CatheterEnv):
    def __init__(self, grids=None, config=None, **config_overrides):
        super().__init__(grids, config, ndim=2, **config_overrides)


class Catheter3DEnv(CatheterEnv):
    def __init__(self, grids=None, config=None, **config_overrides):
        super().__init__(grids, config, ndim=3, **config_overrides)


def register_envs() -> None:
    for ndim, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"{__name__}:Catheter{ndim}DEnv")


register_envs()
