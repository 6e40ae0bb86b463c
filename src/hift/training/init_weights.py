"""The initial weights of a training run: a whole-model checkpoint and/or backbone-only weights
(:func:`load_initial_weights`, strict), and the start of the box regression output
(:func:`initialise_box_output`, see ``TrainConfig.box_init_distance``).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from hift.io.checkpoint import load_state_strict, read_checkpoint, split_checkpoint


def resolve_path(path: str, base_dir: Path) -> Path:
    """``path`` with ``~`` expanded, taken from ``base_dir`` when relative."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else base_dir / p


def load_initial_weights(model: torch.nn.Module, init_weights: str = "", init_backbone: str = "",
                         base_dir: Path = Path(".")) -> None:
    """Initialise ``model`` from a whole-model checkpoint and/or backbone-only weights (strict).
    One exception to strictness: a checkpoint without the point-wise correlation branch
    (``ModelConfig.pointwise_correlation``) initialises a model with it, the branch keeping its
    zero start, so that the model first computes what the checkpoint's network computes."""
    if init_weights:
        path = resolve_path(init_weights, base_dir)
        state, config, released = split_checkpoint(read_checkpoint(path), path)
        load_state_strict(model, _with_new_pointwise_branch(model, state), path, released)
    if init_backbone:
        from hift.models.layout import strip_module_prefix

        path = resolve_path(init_backbone, base_dir)
        data = read_checkpoint(path)
        state = data["state_dict"] if isinstance(data.get("state_dict"), dict) else data
        state = strip_module_prefix(state)
        if any(k.startswith("backbone.") for k in state):
            state = {k[len("backbone."):]: v for k, v in state.items() if k.startswith("backbone.")}
        state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()
                 if isinstance(v, torch.Tensor)}
        load_state_strict(model.backbone, state, path)


def _with_new_pointwise_branch(model: torch.nn.Module, state):
    """``state`` with the model's own (zero-start) point-wise branch added where ``state`` has none of it."""
    branch = {key: value for key, value in model.state_dict().items() if key.startswith("pointwise_low.")}
    if not branch or any(key in state for key in branch):
        return state
    return {**state, **branch}


def initialise_box_output(model: torch.nn.Module, distance: float, weight_std: float = 1e-3) -> None:
    """Start the regression output at a valid box of ``distance`` pixels on each side of every cell
    (bias tanh(distance / 143), weights N(0, weight_std)); see ``TrainConfig.box_init_distance``."""
    from hift.models.grid import LOC_SCALE

    conv = model.head.box_output
    with torch.no_grad():
        torch.nn.init.normal_(conv.weight, std=weight_std)
        conv.bias.fill_(math.tanh(distance / LOC_SCALE))
