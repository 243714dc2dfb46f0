"""Model I/O: trained GA3C models on disk, their cards, and where the shipped ones live.

A model is a ``.safetensors`` file of the :class:`.network.ActorCritic` weights (never a pickle)
and a JSON card beside it that holds the training config the model was trained with; the network
is rebuilt from its model part (:class:`.config.ModelConfig`). Planners load models through this module and never import the trainer.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch


from ..errors import InputReadError, PlannerInputError
from ..io_utils import atomic_path
from ..resources import models_dir
from .config import ModelConfig
from .network import ActorCritic

MODEL_NAME = "model.safetensors"
CARD_NAME = "model_card.json"
MODEL_FORMAT = "CatheterRLPlanner-ActorCritic-1"
ACTION_SPACES = ("grid", "steer")
# The shipped models each dimension uses by default: the action space whose leave-one-out
# evaluation is best measured (README, "GA3C action spaces"); the other stays one option away.
DEFAULT_ACTION_SPACES = {2: "steer", 3: "steer"}


def card_path_for(model_path: str | os.PathLike) -> Path:
    """``model.safetensors`` -> ``model_card.json``; ``ga3c_2d.safetensors`` -> ``ga3c_2d_card.json``."""
    model_path = Path(model_path)
    stem = model_path.name[:-len(".safetensors")] if model_path.name.endswith(".safetensors") else model_path.stem
    return model_path.with_name(f"{stem}_card.json")


def training_patients(model_path: str | os.PathLike) -> set[int]:
    """The cohort patients a model's card lists among its training maps (empty without a card)."""
    from ..io_utils import read_json_file

    card_path = card_path_for(model_path)
    if not card_path.is_file():
        return set()
    card = read_json_file(card_path, "model card", max_bytes=16 * 2 ** 20)
    maps = card.get("training_maps") if isinstance(card, dict) else None
    return {int(item["patient"]) for item in maps or [] if isinstance(item, dict) and item.get("source") == "cohort"
            and isinstance(item.get("patient"), int)}


def save_model_weights(network: ActorCritic, path: str | os.PathLike) -> Path:
    """Write the network's weights as safetensors, atomically (the card is the caller's)."""
    from safetensors.torch import save_file

    path = Path(path)
    tensors = {name: tensor.detach().contiguous() for name, tensor in network.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"format": MODEL_FORMAT})
    return path


def load_model(model_path: str | os.PathLike) -> tuple[ActorCritic, dict]:
    """A model file (``.safetensors``) and the card beside it; never unpickles anything."""
    from safetensors.torch import load_file

    model_path = Path(model_path)
    card_path = card_path_for(model_path)
    if not model_path.exists():
        raise InputReadError(f"model '{model_path}' does not exist")
    if not card_path.exists():
        raise InputReadError(f"model card '{card_path}' is missing; a model needs its card to be used")
    for path in (model_path, card_path):
        if not path.is_file():
            raise InputReadError(f"'{path}' is not a regular file")
    try:
        card = json.loads(card_path.read_text(encoding="utf-8"))
        tensors = load_file(str(model_path))
    except Exception as error:
        raise InputReadError(f"cannot load model '{model_path}' ({str(error).splitlines()[0][:200]})") from None
    if not isinstance(card, dict) or not isinstance(card.get("config"), dict):
        raise InputReadError(f"model card '{card_path}' holds no training config (a 'config' object)")
    try:
        config = ModelConfig.from_settings(card["config"])
    except PlannerInputError as error:
        raise InputReadError(f"model card '{card_path}': {error}") from None
    network = ActorCritic(config.env, config.network)
    expected = network.state_dict()
    for name, tensor in tensors.items():
        if name not in expected:
            raise InputReadError(f"model '{model_path}' has a tensor '{name}' its card's network does not have")
        if tuple(tensor.shape) != tuple(expected[name].shape):
            raise InputReadError(f"model '{model_path}': tensor '{name}' has shape {tuple(tensor.shape)}, its card's "
                                 f"network needs {tuple(expected[name].shape)}")
        if tensor.dtype != expected[name].dtype:
            raise InputReadError(f"model '{model_path}': tensor '{name}' is {tensor.dtype}, the network needs "
                                 f"{expected[name].dtype}")
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise InputReadError(f"model '{model_path}': tensor '{name}' holds NaN or infinite weights")
    missing = sorted(set(expected) - set(tensors))
    if missing:
        raise InputReadError(f"model '{model_path}' lacks tensors {', '.join(missing[:5])}")
    network.load_state_dict(tensors)
    network.eval()
    return network, card


def model_stem(ndim: int, action_space: str | None = None, ramped: bool = False) -> str:
    """The shipped models' file stem: ``ga3c_2d`` (the paper's cell moves), ``ga3c_steer_2d``, or
    ``ga3c_steer_ramped_2d`` (steering a curvature that ramps at a bounded rate: :mod:`..rl.ramped_env`)."""
    action_space = action_space or DEFAULT_ACTION_SPACES[ndim]
    if action_space not in ACTION_SPACES:
        raise PlannerInputError(f"the GA3C action space must be one of {ACTION_SPACES}, got {action_space!r}")
    if action_space == "grid":
        if ramped:
            raise PlannerInputError("a curvature rate bound needs the steering action space; the cell moves have none")
        return f"ga3c_{ndim}d"
    return f"ga3c_{action_space}_ramped_{ndim}d" if ramped else f"ga3c_{action_space}_{ndim}d"


def default_model_path(ndim: int, action_space: str | None = None, ramped: bool = False) -> Path:
    """The shipped default model of a dimension and action space (Resources/Models); ``ramped`` for a
    device whose curvature rate is bounded."""
    return models_dir() / f"{model_stem(ndim, action_space, ramped)}.safetensors"


def fold_model_path(dim: int, fold: int, model_dir=None, action_space: str | None = None, ramped: bool = False) -> Path:
    """The leave-one-out model of a fold: ``ga3c[_steer[_ramped]]_<dim>d_fold<N>.safetensors`` (shipped in
    Resources/Models/folds)."""
    folder = Path(model_dir) if model_dir else models_dir() / "folds"
    return folder / f"{model_stem(dim, action_space, ramped)}_fold{fold}.safetensors"
