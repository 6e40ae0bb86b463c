"""The state of a run besides the model: random generators, and the checks that a saved
training state fits the run resuming it.

A checkpoint of :class:`hift.training.loop.Trainer` holds ``kind: STATE_KIND``, the optimizer,
schedule and AMP scaler states, the RNG states of every rank (:func:`rng_state`, gathered by
:func:`gather_objects`) and the counters (step, epoch, position in the epoch, best AUC, skipped
images and steps).
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Dict, Mapping

import numpy as np
import torch

from hift.config import to_dict
from hift.errors import CheckpointError
from hift.io.checkpoint import split_checkpoint
from hift.training.distributed import DistributedContext

STATE_KIND = "hift-training-state"


def rng_state() -> Dict:
    """python, numpy and torch (CPU and CUDA) generator states as plain data and tensors."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": [version, list(internal), gauss],
        "numpy": [kind, torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Dict) -> None:
    """Restore what :func:`rng_state` returned."""
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(v) for v in internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.int64).astype(np.uint32), int(pos), int(has_gauss), float(cached)))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def gather_objects(value, context: DistributedContext) -> list:
    """``value`` of every rank, in rank order (``[value]`` in one process; collective)."""
    if not context.is_distributed:
        return [value]
    import torch.distributed as dist

    out = [None] * context.world_size
    dist.all_gather_object(out, value)
    return out


def resumable_state(data: Mapping, path: Path, run_model_config) -> Dict[str, torch.Tensor]:
    """The model state of checkpoint ``data`` (read from ``path``) for a run of
    ``run_model_config`` to resume; refuses (one line) a checkpoint without a training state or
    of another model config (``backbone_pretrained`` only says how a fresh model is initialised
    and is not compared)."""
    if data.get("kind") != STATE_KIND:
        raise CheckpointError(f"{path}: holds no training state (a model-only checkpoint cannot be resumed; "
                              "start a new run instead)")
    state, model_config, _ = split_checkpoint(data, path)
    ignore = {"backbone_pretrained": None}
    if {**to_dict(model_config), **ignore} != {**to_dict(run_model_config), **ignore}:
        raise CheckpointError(f"{path}: the checkpoint's model config differs from this run's model section")
    return state
