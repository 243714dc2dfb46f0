"""Training configuration: one dataclass, saved beside every run and every model.

It lives in the model layer because a model card is read here: loading a model rebuilds its
network from the card's config and refuses a card whose settings are unknown or out of range,
before any tensor is allocated. How a run uses the settings is training's (:mod:`..training.ga3c`)."""

from __future__ import annotations

import math
import os
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

from ..errors import InputReadError, PlannerInputError
from ..anatomy.cohort import DEFAULT_PATIENT_IDS
from ..rl.env_base import EnvConfig


# A layer wider than this is a typo, not a model: fc_size 1e7 asked for 37 GB.
MAX_LAYER_SIZE = 4096


def _check_field_types(config) -> None:
    """Every field holds a value of its default's type (ints for ints, finite numbers for floats)."""
    for spec in fields(config):
        value = getattr(config, spec.name)
        if value is None and "None" in str(spec.type):
            continue
        default = spec.default if spec.default is not MISSING else None
        if spec.default_factory is not MISSING:
            default = spec.default_factory()
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        elif isinstance(default, str):
            ok = isinstance(value, str)
        elif isinstance(default, tuple):
            ok = isinstance(value, tuple) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                  for v in value)
        else:
            continue
        if not ok:
            raise PlannerInputError(f"{spec.name} must be a {'finite number' if isinstance(default, float) else type(default).__name__}"
                                    f", got {value!r}")


@dataclass
class NetworkConfig:
    conv_channels: tuple[int, int] = (16, 32)
    fc_size: int = 128
    lstm_size: int = 64
    # Steering only: score each bend from its own look-ahead and aim with one small network shared
    # by all bends, added to the actor's logits (the bends share their meaning; the actor alone
    # would have to learn each bend's features separately).
    action_feature_head: bool = False


@dataclass
class TrainConfig:
    # --- maps (III-G: every episode draws a map, a start and a target) -------------------
    map_source: str = "cohort"                  # "cohort" or "synthetic" (random blob maps, for tests)
    train_patients: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    holdout_patient: int | None = 7             # leave-one-out: never trained on
    cohort_resolution: str = "reduced"
    grid_spacing_mm: float = 2.0
    # One policy for several catheters: every training map is used at each of these diameters
    # (None: the grids' own diameter). The steering observation carries the radius (env.observe_device).
    catheter_diameters_mm: tuple[float, ...] | None = None
    synthetic_maps: int = 6
    synthetic_shape: tuple[int, ...] = (32, 32)
    synthetic_seed: int = 0
    env: EnvConfig = field(default_factory=lambda: EnvConfig(start_region="free", target_region="free"))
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

    def validate(self) -> "TrainConfig":
        """Refuse settings of the wrong type or out of range, with the setting's name."""
        _check_field_types(self)
        _check_field_types(self.network)
        positive = ("learning_rate", "optimizer_eps", "max_grad_norm", "reward_scale", "checkpoint_minutes",
                    "log_seconds", "grid_spacing_mm")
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
        if self.catheter_diameters_mm is not None:
            diameters = self.catheter_diameters_mm
            if not diameters or not all(isinstance(d, (int, float)) and 0 < d <= 10 for d in diameters):
                raise PlannerInputError(f"catheter_diameters_mm must be diameters in (0, 10] mm, got {diameters}")
        if self.map_source == "cohort" and not self.train_patients:
            raise PlannerInputError("train_patients is empty: a cohort run needs at least one training patient")
        for patient in self.train_patients + ((self.holdout_patient,) if self.holdout_patient is not None else ()):
            if patient not in DEFAULT_PATIENT_IDS:
                raise PlannerInputError(f"patient {patient} is not in the cohort (patients "
                                        f"{DEFAULT_PATIENT_IDS[0]}-{DEFAULT_PATIENT_IDS[-1]})")
        network = self.network
        if len(network.conv_channels) != 2 or not all(1 <= c <= 512 for c in network.conv_channels):
            raise PlannerInputError(f"conv_channels must be two sizes in 1..512, got {network.conv_channels}")
        for name in ("fc_size", "lstm_size"):
            if not 1 <= getattr(network, name) <= MAX_LAYER_SIZE:
                raise PlannerInputError(f"{name} must be in 1..{MAX_LAYER_SIZE}, got {getattr(network, name)}")
        if self.map_source not in ("cohort", "synthetic"):
            raise PlannerInputError(f"map_source must be 'cohort' or 'synthetic', got {self.map_source!r}")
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
        self.env.resolved()
        return self

    # --- files ------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, payload: dict) -> "TrainConfig":
        """A config from its JSON form; unknown keys and wrong types are refused by name."""
        if not isinstance(payload, dict):
            raise PlannerInputError(f"a training config is a JSON object, got {type(payload).__name__}")
        for name in ("env", "network"):
            if name in payload and not isinstance(payload[name], dict):
                raise PlannerInputError(f"'{name}' must be a JSON object, got {payload[name]!r}")
        for name in ("train_patients", "synthetic_shape", "bend_levels", "conv_channels"):
            container = payload.get("network", {}) if name == "conv_channels" else (
                payload.get("env", {}) if name == "bend_levels" else payload)
            if name in container and not isinstance(container[name], (list, tuple)):
                raise PlannerInputError(f"'{name}' must be a list, got {container[name]!r}")
        known = {f.name for f in fields(cls)}
        unknown = set(payload) - known
        if unknown:
            raise PlannerInputError(f"unknown training settings: {', '.join(sorted(unknown))}")
        values = dict(payload)
        if "env" in values:
            env_known = {f.name for f in fields(EnvConfig)}
            bad = set(values["env"]) - env_known
            if bad:
                raise PlannerInputError(f"unknown env settings: {', '.join(sorted(bad))}")
            env = dict(values["env"])
            for name in ("bend_levels", "kappa_range_per_mm", "curvature_rate_range_per_mm2"):   # JSON lists -> tuples
                if isinstance(env.get(name), list):
                    env[name] = tuple(env[name])
            values["env"] = EnvConfig(**env)
        if "network" in values:
            network = dict(values["network"])
            if "conv_channels" in network:
                network["conv_channels"] = tuple(network["conv_channels"])
            bad = set(network) - {f.name for f in fields(NetworkConfig)}
            if bad:
                raise PlannerInputError(f"unknown network settings: {', '.join(sorted(bad))}")
            values["network"] = NetworkConfig(**network)
        for name in ("train_patients", "synthetic_shape", "catheter_diameters_mm"):
            if isinstance(values.get(name), list):
                values[name] = tuple(values[name])
        config = cls(**values)
        _check_field_types(config.env)
        return config.validate()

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
