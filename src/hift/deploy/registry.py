"""The backends by name: :data:`BACKEND_BUILDERS` and :func:`make_backend`, above the modules that
implement them (:mod:`hift.deploy.backends`, :mod:`hift.deploy.openvino`) and the measured choice
among them (:mod:`hift.deploy.auto`), so that none of those imports another's registry."""

from __future__ import annotations

from functools import partial
from typing import Callable, Dict, Optional, Union

import torch

from hift.deploy.backends import EagerBackend, FusedBackend, make_onnx_backend
from hift.deploy.tensorrt import make_tensorrt_backend
from hift.errors import InputError
from hift.tracking.backend import TrackerBackend


def _onnx_on_cpu(name: str, model: torch.nn.Module, device: torch.device, threads: Optional[int]) -> TrackerBackend:
    if device.type != "cpu":
        raise InputError(f"the {name} backend runs on the CPU only here (use --device cpu)")
    if name == "openvino":
        from hift.deploy.openvino import make_openvino_backend

        return make_openvino_backend(model, threads=threads)
    return make_onnx_backend(model, int8=name == "int8", threads=threads)


def _fastest(model: torch.nn.Module, device: torch.device, threads: Optional[int]) -> TrackerBackend:
    """``auto``: the backend :func:`hift.deploy.auto.choose_backend` measures fastest for ``model`` here."""
    from hift.deploy.auto import choose_backend

    chosen, built = choose_backend(model, device, lambda candidate: make_backend(candidate, model, device, threads))
    return built if built is not None else make_backend(chosen, model, device, threads)


#: backend name -> builder(model, device, threads)
BACKEND_BUILDERS: Dict[str, Callable[[torch.nn.Module, torch.device, Optional[int]], TrackerBackend]] = {
    "eager": lambda model, device, threads: EagerBackend(model, device),
    "fused": lambda model, device, threads: FusedBackend(model, device),
    "onnxruntime": partial(_onnx_on_cpu, "onnxruntime"),
    "int8": partial(_onnx_on_cpu, "int8"),
    "openvino": partial(_onnx_on_cpu, "openvino"),
    "tensorrt": make_tensorrt_backend,
    "auto": lambda model, device, threads: _fastest(model, device, threads),
}
BACKENDS = tuple(BACKEND_BUILDERS)


def make_backend(name: str, model: torch.nn.Module, device: Union[str, torch.device] = "cpu",
                 threads: Optional[int] = None) -> TrackerBackend:
    """The backend called ``name`` (one of :data:`BACKENDS`) running ``model`` on ``device``;
    ``threads``: onnxruntime's intra-op threads (default: torch's thread count)."""
    builder = BACKEND_BUILDERS.get(name)
    if builder is None:
        raise InputError(f"unknown backend {name!r} (known: {', '.join(BACKENDS)})")
    return builder(model, torch.device(device), threads)
