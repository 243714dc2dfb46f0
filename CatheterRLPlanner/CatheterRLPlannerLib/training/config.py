"""Training configuration: one dataclass, saved beside every run and in every model's card.

Its model part (:class:`..model.config.ModelConfig`: the env, the network, the maps' source and
spacing, the diameters) is the model layer's, which reads it back from a card to plan; the rest
says how a run trains, and is checked here."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from ..anatomy.cohort import DEFAULT_PATIENT_IDS
from ..errors import InputReadError, PlannerInputError
from ..model.config import (DEFAULT_GRID_SPACING_MM, DEFAULT_MAP_SOURCE, ModelConfig, NetworkConfig,
                            check_field_types, default_env_config, env_config_from_dict, network_config_from_dict)
from ..rl.env_base import EnvConfig


@dataclass
class TrainConfig:
    # --- maps (III-G: every episode draws a map, a start and a target) -------------------
    map_source: str = DEFAULT_MAP_SOURCE        # "cohort" or "synthetic" (random blob maps, for tests)
    train_patients: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    holdout_patient: int | None = 7             # leave-one-out: never trained on
    cohort_resolution: str = "reduced"
    grid_spacing_mm: float = DEFAULT_GRID_SPACING_MM
    # One policy for several catheters: every training map is used at each of these diameters
    # (None: the grids' own diameter). The steering observation carries the radius (env.observe_device).
    catheter_diameters_mm: tuple[float, ...] | None = None
    synthetic_maps: int = 6
    synthetic_shape: tuple[int, ...] = (32, 32)
    synthetic_seed: int = 0
    env: EnvConfig = field(default_factory=default_env_config)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    # --- GA3C -----------------------------------------------------------------------------
    agents: int = 2                             # agent processes; each steps a batch of environments
    envs_per_agent: int = 256
    t_max: int = 5                              # n-step return horizon (GA3C default)
    gamma: float = 0.99
    entropy_beta: float = 0.05
    value_coefficient: float = 0.5
    reward_scale: float = 1.0                   # multiplies rewards (never clipped)
    normalize_advantage: bool = True            # standardise advantages per update (policy loss only)
    optimizer: str = "adam"                     # "adam" or "rmsprop"
    learning_rate: float = 1e-3
    rmsprop_alpha: float = 0.99
    optimizer_eps: float = 1e-5
    max_grad_norm: float = 0.5
    predictor_max_batch_agents: int = 4         # a predictor forward batches up to this many agents' requests
    segments_per_update: int = 1                # the trainer batches this many segments per update
    torch_threads: int = 1                      # per thread in the main process (predictor and trainer)
    # --- exploration (III-F): Boltzmann temperature and MC dropout, both annealed -----------
    temperature_start: float = 4.0
    temperature_end: float = 1.0
    dropout_start: float = 0.2
    dropout_end: float = 0.0
    anneal_steps: int = 2_000_000
    # --- run ------------------------------------------------------------------------------
    total_steps: int = 10_000_000
    seed: int = 0
    checkpoint_minutes: float = 10.0
    log_seconds: float = 10.0
    eval_episodes: int = 200

    def model_config(self) -> ModelConfig:
        """The model's part of this config: what a card gives a planner."""
        return ModelConfig(**{spec.name: getattr(self, spec.name) for spec in fields(ModelConfig)})

    def validate(self) -> "TrainConfig":
        """Refuse settings of the wrong type or out of range, with the setting's name."""
        check_field_types(self)
        self.model_config().validate()
        positive = ("learning_rate", "optimizer_eps", "max_grad_norm", "reward_scale", "checkpoint_minutes",
                    "log_seconds")
        for name in positive:
            if not getattr(self, name) > 0:
                raise PlannerInputError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("entropy_beta", "value_coefficient", "eval_episodes"):
            if not getattr(self, name) >= 0:
                raise PlannerInputError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("dropout_start", "dropout_end"):
            if not 0 <= getattr(self, name) < 1:
                raise PlannerInputError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0 < self.rmsprop_alpha < 1:
            raise PlannerInputError(f"rmsprop_alpha must be in (0, 1), got {self.rmsprop_alpha}")
        for name in ("predictor_max_batch_agents", "torch_threads", "anneal_steps", "synthetic_maps"):
            if getattr(self, name) < 1:
                raise PlannerInputError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.map_source == "cohort" and not self.train_patients:
            raise PlannerInputError("train_patients is empty: a cohort run needs at least one training patient")
        for patient in self.train_patients + ((self.holdout_patient,) if self.holdout_patient is not None else ()):
            if patient not in DEFAULT_PATIENT_IDS:
                raise PlannerInputError(f"patient {patient} is not in the cohort (patients "
                                        f"{DEFAULT_PATIENT_IDS[0]}-{DEFAULT_PATIENT_IDS[-1]})")
        if self.holdout_patient is not None and self.holdout_patient in self.train_patients:
            raise PlannerInputError(f"holdout patient {self.holdout_patient} is also a training patient")
        if self.optimizer not in ("adam", "rmsprop"):
            raise PlannerInputError(f"optimizer must be 'adam' or 'rmsprop', got {self.optimizer!r}")
        # Upper bounds before anything is allocated: each is far beyond what one machine trains with.
        for name, high in (("agents", 256), ("envs_per_agent", 4096), ("t_max", 10_000), ("total_steps", 10 ** 12),
                           ("segments_per_update", 4096), ("eval_episodes", 100_000), ("synthetic_maps", 100_000),
                           ("predictor_max_batch_agents", 4096), ("torch_threads", 256)):
            value = getattr(self, name)
            if not 1 <= value <= high and not (name == "eval_episodes" and value == 0):
                raise PlannerInputError(f"{name} must be in [1, {high:,}], got {value}")
        if len(self.synthetic_shape) not in (2, 3) or not all(8 <= n <= 512 for n in self.synthetic_shape):
            raise PlannerInputError(f"synthetic_shape must be 2 or 3 sizes in [8, 512], got {self.synthetic_shape}")
        if not 0 < self.gamma <= 1:
            raise PlannerInputError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.temperature_end <= 0 or self.temperature_start <= 0:
            raise PlannerInputError("temperatures must be positive")
        return self

    # --- files ------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, payload: dict) -> "TrainConfig":
        """A config from its JSON form; unknown keys and wrong types are refused by name."""
        if not isinstance(payload, dict):
            raise PlannerInputError(f"a training config is a JSON object, got {type(payload).__name__}")
        unknown = set(payload) - {f.name for f in fields(cls)}
        if unknown:
            raise PlannerInputError(f"unknown training settings: {', '.join(sorted(unknown))}")
        values = dict(payload)
        if "env" in values:
            values["env"] = env_config_from_dict(values["env"])
        if "network" in values:
            values["network"] = network_config_from_dict(values["network"])
        for name in ("train_patients", "synthetic_shape", "catheter_diameters_mm"):
            if name in values and values[name] is not None:
                if not isinstance(values[name], (list, tuple)):
                    raise PlannerInputError(f"'{name}' must be a list, got {values[name]!r}")
                values[name] = tuple(values[name])
        return cls(**values).validate()

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TrainConfig":
        from ..io_utils import read_json_file

        path = Path(path)
        payload = read_json_file(path, "config file", max_bytes=2 ** 20)
        if not isinstance(payload, dict):
            raise InputReadError(f"config file '{path}' must hold a JSON object")
        return cls.from_dict(payload)

    def save(self, path: str | os.PathLike) -> None:
        from ..io_utils import write_json_atomic
        write_json_atomic(path, self.to_dict())
