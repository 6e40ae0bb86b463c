"""What the fused path measures, once per machine: where it is kept and under which keys.

Three things are cached under :func:`cache_dir` (``$HIFT_CACHE_DIR``, default ``~/.cache/hift``),
so that a run on a machine that has run the same model before starts without measuring:

- ``conv_algorithms.json``: each layer's measured algorithm, keyed by :func:`machine_key` (CPU
  model, torch version, thread count, device, the algorithm set) and the layer's signature;
- ``network_checks.json``: the outcome of the whole search step's float64 check (which choices it
  undid, the errors), keyed by :func:`network_check_key` (the machine key, the model fingerprint,
  the input shapes and the choices checked);
- ``traces/<key digest>.pt``: the head's frozen TorchScript trace (:func:`trace_path`).

A damaged or unreadable cache entry is measured again; an unwritable cache folder only costs the
measurement next time. :class:`StartupNotice` says, in one line on stderr, when a run must measure.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
from pathlib import Path
from typing import Optional, Sequence

import torch
from torch import nn

from hift.deploy.conv_algorithms import CONV_ALGORITHMS

# Bump when the meaning of a cached network check or trace changes (older entries are then unused).
STARTUP_CACHE_VERSION = 3


def cache_dir() -> Path:
    """hift's cache folder: ``$HIFT_CACHE_DIR``, else ``~/.cache/hift``."""
    return Path(os.environ.get("HIFT_CACHE_DIR") or Path.home() / ".cache" / "hift")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else what Python's platform says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_flags() -> set:
    """The CPU's ISA flags (``/proc/cpuinfo`` on Linux; empty where unknown)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def machine_key(device: torch.device) -> str:
    """What a measured choice depends on besides the layer: CPU model, torch, thread count, and
    the algorithms there were to choose from (a choice among fewer is measured again)."""
    return (f"{cpu_model()} | torch {torch.__version__} | {torch.get_num_threads()} threads | {device.type}"
            f" | {' '.join(CONV_ALGORITHMS)}")


def layer_signature(conv: nn.Conv2d, x_shape: Sequence[int]) -> str:
    """The layer as the algorithm choice sees it: class, channels, kernel, stride, padding, groups, input shape."""
    return (f"{type(conv).__mro__[2].__name__} {conv.in_channels}->{conv.out_channels} k{tuple(conv.kernel_size)} "
            f"s{tuple(conv.stride)} p{conv.padding} g{conv.groups} in{tuple(x_shape)}")


def model_fingerprint(model: nn.Module) -> str:
    """Hex digest of ``model``'s config and weights, computed once per module object (the
    inference copy's weights are constants)."""
    known = model.__dict__.get("_hift_fingerprint")
    if known is None:
        from hift.io.checkpoint import state_digest

        known = model.__dict__["_hift_fingerprint"] = state_digest(model, repr(getattr(model, "config", None)))[:16]
    return known


def shapes_text(tensors: Sequence[torch.Tensor]) -> str:
    """``1x96x35x35,1x256x...`` of a list of tensors (part of the cache keys)."""
    return ",".join("x".join(str(side) for side in tensor.shape) for tensor in tensors)


def network_check_key(device: torch.device, model: nn.Module, search_image: torch.Tensor,
                      template_features: Sequence[torch.Tensor], choices: Sequence[str]) -> str:
    """Key of one network check: machine, model, input shapes, and the per-layer choices it checks
    (``choices``: "layer size algorithm" strings; a new measurement is checked again)."""
    digest = hashlib.sha1("\n".join(sorted(choices)).encode()).hexdigest()[:16]
    return (f"v{STARTUP_CACHE_VERSION} | {machine_key(device)} | model {model_fingerprint(model)}"
            f" | search {shapes_text([search_image])} | template {shapes_text(template_features)} | choices {digest}")


def trace_path(key: str) -> Path:
    """File of the cached head trace of ``key`` (digest-named: the key is long)."""
    digest = hashlib.sha1(f"v{STARTUP_CACHE_VERSION} | {key}".encode()).hexdigest()[:24]
    return cache_dir() / "traces" / f"head-{digest}.pt"


def read_cache(path: Path) -> dict:
    """The JSON object in ``path``; {} when there is none or it is damaged (measure again)."""
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def write_cache(path: Path, data: dict) -> None:
    """Write ``data`` as JSON atomically; an unwritable cache folder is ignored."""
    from hift.errors import HiftError
    from hift.io.atomic import write_text_atomic

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
    except (OSError, HiftError):  # a read-only cache only costs the measurement next time
        pass


def update_cache(path: Path, key: str, value) -> None:
    """Set ``key`` in the JSON cache ``path`` to ``value``, re-reading it first (another process
    may have added entries meanwhile)."""
    data = read_cache(path)
    data[key] = value
    write_cache(path, data)


class StartupNotice:
    """Says once, in one line on stderr, that this run measures what is not cached yet (the first
    run of a model on a machine, thread count or torch version): the wait before the first frame
    is then explained."""

    def __init__(self, stream=None):
        self.stream = stream
        self.said = False

    def __call__(self, what: str) -> None:
        if self.said:
            return
        self.said = True
        print(f"hift: {what} on this CPU for this model, once (cached in {cache_dir()})",
              file=self.stream or sys.stderr, flush=True)


def cached_entry(path: Path, key: str) -> Optional[dict]:
    """The dict cached under ``key`` in the JSON cache ``path``, or None."""
    value = read_cache(path).get(key)
    return value if isinstance(value, dict) else None
