"""What a model knows of its world: its network's shape and the settings its inputs depend on.

A model card holds the whole training config the model was trained with
(:class:`..training.config.TrainConfig`). Planning reads from it only :class:`ModelConfig`: the
environment config, the network config, the maps' source and spacing, and the catheter diameters.
Those are refused here when unknown, of the wrong type or out of range, before any tensor is
allocated. The training-only settings (learning rate, agents, ...) are training's to check.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields

from ..errors import PlannerInputError
from ..rl.env_base import EnvConfig


# A layer wider than this is a typo, not a model: fc_size 1e7 asked for 37 GB.
MAX_LAYER_SIZE = 4096
MAP_SOURCES = ("cohort", "synthetic")       # the cohort's grids, or random blob maps (for tests)
DEFAULT_MAP_SOURCE = "cohort"
DEFAULT_GRID_SPACING_MM = 2.0


def default_env_config() -> EnvConfig:
    """The environment a run trains in unless its config says otherwise."""
    return EnvConfig(start_region="free", target_region="free")


def check_field_types(config) -> None:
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

    def validate(self) -> "NetworkConfig":
        check_field_types(self)
        if len(self.conv_channels) != 2 or not all(1 <= c <= 512 for c in self.conv_channels):
            raise PlannerInputError(f"conv_channels must be two sizes in 1..512, got {self.conv_channels}")
        for name in ("fc_size", "lstm_size"):
            if not 1 <= getattr(self, name) <= MAX_LAYER_SIZE:
                raise PlannerInputError(f"{name} must be in 1..{MAX_LAYER_SIZE}, got {getattr(self, name)}")
        return self


def _object(payload, name: str) -> dict:
    if not isinstance(payload, dict):
        raise PlannerInputError(f"'{name}' must be a JSON object, got {payload!r}")
    return dict(payload)


def _known(payload: dict, cls, what: str) -> None:
    unknown = set(payload) - {f.name for f in fields(cls)}
    if unknown:
        raise PlannerInputError(f"unknown {what} settings: {', '.join(sorted(unknown))}")


def _tuples(values: dict, names) -> dict:
    """JSON lists -> tuples for the tuple fields ``names``; any other type is refused by name."""
    for name in names:
        if name in values and values[name] is not None:
            if not isinstance(values[name], (list, tuple)):
                raise PlannerInputError(f"'{name}' must be a list, got {values[name]!r}")
            values[name] = tuple(values[name])
    return values


def env_config_from_dict(payload) -> EnvConfig:
    """An environment config from its JSON form (a card's or a training config's ``env``)."""
    values = _object(payload, "env")
    _known(values, EnvConfig, "env")
    if "bend_levels" in values and not isinstance(values["bend_levels"], (list, tuple)):
        raise PlannerInputError(f"'bend_levels' must be a list, got {values['bend_levels']!r}")
    for name in ("bend_levels", "kappa_range_per_mm", "curvature_rate_range_per_mm2"):
        if isinstance(values.get(name), list):
            values[name] = tuple(values[name])
    env = EnvConfig(**values)
    check_field_types(env)
    return env


def network_config_from_dict(payload) -> NetworkConfig:
    """A network config from its JSON form (a card's or a training config's ``network``)."""
    values = _tuples(_object(payload, "network"), ("conv_channels",))
    _known(values, NetworkConfig, "network")
    return NetworkConfig(**values)


@dataclass
class ModelConfig:
    """The settings a model's inputs and outputs depend on, as its card records them."""
    env: EnvConfig = field(default_factory=default_env_config)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    map_source: str = DEFAULT_MAP_SOURCE
    grid_spacing_mm: float = DEFAULT_GRID_SPACING_MM
    # One policy for several catheters (None: the grids' own diameter).
    catheter_diameters_mm: tuple[float, ...] | None = None

    def validate(self) -> "ModelConfig":
        check_field_types(self)
        self.network.validate()
        if self.map_source not in MAP_SOURCES:
            raise PlannerInputError(f"map_source must be 'cohort' or 'synthetic', got {self.map_source!r}")
        if not self.grid_spacing_mm > 0:
            raise PlannerInputError(f"grid_spacing_mm must be positive, got {self.grid_spacing_mm}")
        if self.catheter_diameters_mm is not None:
            diameters = self.catheter_diameters_mm
            if not diameters or not all(isinstance(d, (int, float)) and 0 < d <= 10 for d in diameters):
                raise PlannerInputError(f"catheter_diameters_mm must be diameters in (0, 10] mm, got {diameters}")
        self.env.resolved()
        return self

    @classmethod
    def from_settings(cls, payload) -> "ModelConfig":
        """The model's part of a card's training config; the other settings are training's."""
        if not isinstance(payload, dict):
            raise PlannerInputError(f"a training config is a JSON object, got {type(payload).__name__}")
        values = {spec.name: payload[spec.name] for spec in fields(cls) if spec.name in payload}
        if "env" in values:
            values["env"] = env_config_from_dict(values["env"])
        if "network" in values:
            values["network"] = network_config_from_dict(values["network"])
        return cls(**_tuples(values, ("catheter_diameters_mm",))).validate()


__all__ = ["MAX_LAYER_SIZE", "MAP_SOURCES", "NetworkConfig", "ModelConfig", "check_field_types",
           "default_env_config", "env_config_from_dict", "network_config_from_dict"]
