"""Helpers shared by the command modules: threads, model/tracker construction."""

from __future__ import annotations

from typing import Optional

from hift.errors import InputError


def set_threads(threads: Optional[int]) -> None:
    """Limit PyTorch and OpenCV to ``threads`` CPU threads (None: library defaults)."""
    if threads is None:
        return
    if threads < 1:
        raise InputError(f"--threads must be at least 1, got {threads}")
    import cv2
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


def resolve_weights(weights: Optional[str]) -> str:
    """``--weights`` or the model shipped in the package; a clear error when neither exists."""
    if weights:
        return weights
    from hift.io.checkpoint import default_weights_path

    path = default_weights_path()
    if path is None:
        raise InputError("--weights is required (this installation ships no default model)")
    return str(path)


def build_hift_tracker(weights: Optional[str], device: str = "auto", backend: str = "eager"):
    """A HiFTTracker for a checkpoint path (or the shipped default) on ``device``."""
    from hift.io.checkpoint import load_model
    from hift.tracking.tracker import HiFTTracker, resolve_device

    torch_device = resolve_device(device)
    model = load_model(resolve_weights(weights), device=torch_device)
    if backend == "eager":
        return HiFTTracker(model, device=str(torch_device))
    from hift.deploy.backends import make_backend  # optional fast paths (fused, onnxruntime, int8)

    return HiFTTracker(backend=make_backend(backend, model, torch_device))
