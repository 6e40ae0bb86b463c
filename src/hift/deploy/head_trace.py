"""The head as a frozen TorchScript trace, traced once per machine and model and then loaded.

The head (correlation, transformer, towers) is many small operations whose Python overhead a
trace removes (published network: 16.5 -> 13.9 ms a frame, 2 threads). :func:`trace_head` traces
it; :func:`cached_trace_head` keeps the trace under ``$HIFT_CACHE_DIR/traces`` (keyed by the
machine, the model fingerprint, the feature shapes and the head's convolution algorithms, which
the trace records) and loads it in later runs; a refused trace is remembered as refused. Either
way a trace stands in for the module only when its outputs stay within :data:`TRACE_TOLERANCE` of
the module's on the features at hand.
"""

from __future__ import annotations

import warnings
from typing import Optional, Sequence, Tuple

import torch
from torch import nn

from hift.deploy.conv_algorithms import TunedConv
from hift.deploy.tuning import output_error
from hift.deploy.tuning_cache import StartupNotice, machine_key, model_fingerprint, shapes_text, trace_path

# A traced head is used only when its outputs stay this close to the module's (relative, as
# output_error): the trace runs the same operations, so anything more is a tracing fault.
TRACE_TOLERANCE = 1e-6


class _Head(nn.Module):
    """``model.head_forward`` with flat tensor arguments and a tuple result (what a trace takes)."""

    def __init__(self, model: nn.Module, levels: int):
        super().__init__()
        self.model, self.levels = model, levels

    def forward(self, *features: torch.Tensor) -> Tuple[torch.Tensor, ...]:
        outputs = self.model.head_forward(list(features[:self.levels]), list(features[self.levels:]))
        return tuple(outputs[name] for name in ("cls1", "cls2", "loc"))


def _head_convolutions(model: nn.Module):
    """The tuned convolutions outside the backbone (the backbone runs outside the trace), by name."""
    for child_name, child in model.named_children():
        if child_name != "backbone":
            for name, module in child.named_modules():
                if isinstance(module, TunedConv):
                    yield f"{child_name}.{name}", module


def _head_on_one_thread(model: nn.Module) -> bool:
    """A head convolution runs a one-thread algorithm (a trace would not record the thread switch)."""
    return any(name.endswith("_1thread") for _, conv in _head_convolutions(model) for name in conv.algorithms.values())


def _stands_in(traced, head: nn.Module, inputs: Tuple[torch.Tensor, ...]) -> bool:
    """``traced`` gives ``head``'s outputs on ``inputs`` within :data:`TRACE_TOLERANCE`."""
    with torch.no_grad():
        return output_error(traced(*inputs), head(*inputs)) <= TRACE_TOLERANCE


def trace_head(model: nn.Module, search_features: Sequence[torch.Tensor],
               template_features: Sequence[torch.Tensor]):
    """``model.head_forward`` as a frozen TorchScript trace for features of these shapes, called
    as ``traced(*search_features, *template_features)`` -> (cls1, cls2, loc); None where it cannot
    stand in for the module: a head convolution on a one-thread algorithm, a failing trace, or
    outputs beyond :data:`TRACE_TOLERANCE`."""
    if _head_on_one_thread(model):
        return None
    inputs = tuple(search_features) + tuple(template_features)
    head = _Head(model, len(search_features)).eval()
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # tracer notes on shapes fixed per search size
            traced = torch.jit.freeze(torch.jit.trace(head, inputs, check_trace=False))
            return traced if _stands_in(traced, head, inputs) else None
    except Exception:  # an untraceable head just runs as a module
        return None


def trace_key(model: nn.Module, search_features: Sequence[torch.Tensor],
              template_features: Sequence[torch.Tensor]) -> str:
    """What a head trace depends on: machine and torch (:func:`machine_key`), the model's weights,
    the feature shapes, and the algorithm of each head convolution (the trace records its operations)."""
    device = search_features[0].device
    algorithms = ";".join(f"{name}:{sorted(conv.algorithms.items())}" for name, conv in _head_convolutions(model))
    return (f"{machine_key(device)} | model {model_fingerprint(model)} | search {shapes_text(search_features)}"
            f" | template {shapes_text(template_features)} | {algorithms}")


def _load_trace(path, head: nn.Module, inputs) -> Optional[torch.jit.ScriptModule]:
    """The trace saved in ``path`` when it loads and stands in for ``head``; else None."""
    if not path.is_file():
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch.jit's deprecation note: TorchScript is what runs here
            traced = torch.jit.load(str(path), map_location=inputs[0].device)
        return traced if _stands_in(traced, head, inputs) else None
    except Exception:  # a damaged or foreign file: trace again
        return None


def _save_trace(path, traced) -> None:
    from hift.errors import HiftError
    from hift.io.atomic import atomic_path

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as temporary, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.jit.save(traced, str(temporary))
    except (OSError, RuntimeError, HiftError):  # an unwritable cache only costs the trace next time
        pass


def _save_refusal(path) -> None:
    from hift.errors import HiftError
    from hift.io.atomic import write_text_atomic

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, "the head's trace did not stand in for the module here\n")
    except (OSError, HiftError):  # an unwritable cache only costs the trace next time
        pass


def cached_trace_head(model: nn.Module, search_features: Sequence[torch.Tensor],
                      template_features: Sequence[torch.Tensor], use_cache: bool = True, notice=None):
    """:func:`trace_head`, loaded from the cache when this machine traced this head before (see
    the module docstring); a new trace is saved there. ``notice(what)`` is called before tracing."""
    if _head_on_one_thread(model):
        return None
    path = trace_path(trace_key(model, search_features, template_features)) if use_cache else None
    inputs = tuple(search_features) + tuple(template_features)
    refused = path.with_suffix(".refused") if path is not None else None
    if refused is not None and refused.is_file():
        return None  # traced here before and refused (beyond the tolerance, or untraceable)
    if path is not None:
        loaded = _load_trace(path, _Head(model, len(search_features)).eval(), inputs)
        if loaded is not None:
            return loaded
    (notice or StartupNotice())("tracing the head")
    traced = trace_head(model, search_features, template_features)
    if path is not None:
        _save_trace(path, traced) if traced is not None else _save_refusal(refused)
    return traced
