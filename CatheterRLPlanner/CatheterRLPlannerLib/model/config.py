"""The network's configuration, and the environment and network a model card describes (the
training's own configuration is :mod:`..training.config`)."""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields

from ..errors import PlannerInputError
from ..rl.env_base import EnvConfig


# A layer wider than this is a typo, not a model: fc_size 1e7 asked for 37 GB.
MAX_LAYER_SIZE = 4096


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


def check_network(network: NetworkConfig) -> None:
    """Refuse network sizes out of range, before anything is allocated."""
    if len(network.conv_channels) != 2 or not all(1 <= c <= 512 for c in network.conv_channels):
        raise PlannerInputError(f"conv_channels must be two sizes in 1..512, got {network.conv_channels}")
    for name in ("fc_size", "lstm_size"):
        if not 1 <= getattr(network, name) <= MAX_LAYER_SIZE:
            raise PlannerInputError(f"{name} must be in 1..{MAX_LAYER_SIZE}, got {getattr(network, name)}")


def env_from_dict(payload: dict) -> EnvConfig:
    """An environment config from its JSON form; unknown keys are refused by name."""
    bad = set(payload) - {f.name for f in fields(EnvConfig)}
    if bad:
        raise PlannerInputError(f"unknown env settings: {', '.join(sorted(bad))}")
    env = dict(payload)
    for name in ("bend_levels", "kappa_range_per_mm"):       # JSON has lists; the config holds tuples
        if isinstance(env.get(name), list):
            env[name] = tuple(env[name])
    return EnvConfig(**env)


def network_from_dict(payload: dict) -> NetworkConfig:
    """A network config from its JSON form; unknown keys are refused by name."""
    network = dict(payload)
    if "conv_channels" in network:
        network["conv_channels"] = tuple(network["conv_channels"])
    bad = set(network) - {f.name for f in fields(NetworkConfig)}
    if bad:
        raise PlannerInputError(f"unknown network settings: {', '.join(sorted(bad))}")
    return NetworkConfig(**network)


def card_configs(config: dict) -> tuple[EnvConfig, NetworkConfig]:
    """The environment and the network a model card's training config describes, checked as the
    training checked them (the training's own settings are the trainer's, :mod:`..training.config`)."""
    if not isinstance(config, dict):
        raise PlannerInputError(f"a training config is a JSON object, got {type(config).__name__}")
    for name in ("env", "network"):
        if name in config and not isinstance(config[name], dict):
            raise PlannerInputError(f"'{name}' must be a JSON object, got {config[name]!r}")
    if "conv_channels" in config.get("network", {}) and not isinstance(config["network"]["conv_channels"], (list, tuple)):
        raise PlannerInputError(f"'conv_channels' must be a list, got {config['network']['conv_channels']!r}")
    env = env_from_dict(config.get("env", {})) if "env" in config else EnvConfig(start_region="free", target_region="free")
    network = network_from_dict(config.get("network", {}))
    check_field_types(env)
    check_field_types(network)
    check_network(network)
    env.resolved()
    return env, network
