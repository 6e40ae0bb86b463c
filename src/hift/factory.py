"""The one way to build a tracker: ``build_tracker`` for HiFT, ``build_peer`` for the others.

It sits above ``tracking`` (the tracker and its eager backend) and ``deploy`` (the fused,
onnxruntime and int8 backends), so that neither needs the other; the commands, ``hift test``,
``hift bench``, training validation and ``HiFTTracker.from_checkpoint`` all build here, so that
Python and the CLI get the same tracker from the same weights (default backend: auto).

What ``weights`` may be:
- None: the model shipped in the package;
- a checkpoint file (a released HiFT file or one hift wrote), with the tracker parameters it stores;
- a folder ``hift export --format onnx`` wrote (backend onnxruntime, openvino or int8), with its manifest's;
- a model in memory (``torch.nn.Module``, e.g. during training), with the published parameters.
``params`` (a dict, a ``NAME=VALUE`` list as ``--param`` gives, or a ``TrackerParams``) goes over those.
Nothing here imports torch at module level: ``import hift`` stays light.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

from hift.errors import InputError

#: the backend names (``hift.deploy.registry.BACKEND_BUILDERS`` holds their builders)
BACKEND_NAMES = ("auto", "eager", "fused", "onnxruntime", "openvino", "int8", "tensorrt")
#: the fastest of fused, onnxruntime and openvino for the model on this machine, measured once (deploy/auto.py)
DEFAULT_BACKEND = "auto"
#: the backends that run an exported ONNX folder (auto runs one with onnxruntime)
EXPORTED_BACKENDS = ("onnxruntime", "openvino", "int8", "tensorrt")


def parse_params(items) -> dict:
    """``["window_influence=0.5", ...]`` -> {"window_influence": "0.5"} (values checked later)."""
    overrides = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise InputError(f"--param: expected NAME=VALUE, got {item!r}")
        overrides[name.strip()] = value.strip()
    return overrides


def resolve_weights(weights: Optional[Union[str, Path]], what: str = "--weights") -> str:
    """``weights`` or the model shipped in the package; an InputError naming ``what`` when neither exists."""
    if weights:
        return str(weights)
    from hift.io.checkpoint import default_weights_path

    path = default_weights_path()
    if path is None:
        raise InputError(f"{what} is required (this installation ships no default model)")
    return str(path)


def _overrides(params) -> tuple:
    """(overrides dict, where they came from for error lines) of ``params`` as build_tracker takes it."""
    from hift.tracking.params import TrackerParams

    if params is None:
        return {}, "tracker parameters"
    if isinstance(params, TrackerParams):
        return params.to_dict(), "tracker parameters"
    if isinstance(params, Mapping):
        return dict(params), "tracker parameters"
    return parse_params(params), "--param"


def build_tracker(weights: Any = None, backend: str = DEFAULT_BACKEND, device: str = "auto", params=None,
                  threads: Optional[int] = None):
    """A :class:`hift.tracking.tracker.HiFTTracker` of ``weights`` run by ``backend`` on ``device``
    (see the module docstring for ``weights`` and ``params``); ``threads``: onnxruntime's
    intra-op threads (default: torch's thread count)."""
    import torch

    overrides, where = _overrides(params)
    if isinstance(weights, torch.nn.Module):
        from hift.tracking.params import TrackerParams

        return _tracker_of_model(weights, TrackerParams().with_overrides(overrides, where), backend, device, threads)
    from hift.deploy.backends import is_exported_folder

    if weights and is_exported_folder(weights):
        return _exported_tracker(str(weights), backend, device, overrides, where, threads)
    from hift.io.checkpoint import model_from_checkpoint, read_checkpoint
    from hift.tracking.device import resolve_device
    from hift.tracking.tracker import tracker_params_from_checkpoint

    path = resolve_weights(weights)
    torch_device = resolve_device(device)
    data = read_checkpoint(path)
    # the parameters are checked before the network is built: a bad --param fails fast
    tracker_params = tracker_params_from_checkpoint(data, path).with_overrides(overrides, where)
    return _tracker_of_model(model_from_checkpoint(data, path, torch_device), tracker_params, backend,
                             torch_device, threads)


def _tracker_of_model(model, tracker_params, backend: str, device, threads: Optional[int]):
    from hift.deploy.registry import make_backend
    from hift.tracking.device import resolve_device
    from hift.tracking.tracker import HiFTTracker

    runtime = make_backend(backend, model, resolve_device(str(device)), threads)
    return HiFTTracker(params=tracker_params, backend=runtime)


def _exported_tracker(folder: str, backend: str, device: str, overrides: dict, where: str,
                      threads: Optional[int]):
    """The tracker of a folder ``hift export --format onnx`` wrote: its graphs by onnxruntime (also
    for ``auto``), OpenVINO or onnxruntime in int8, with the tracker parameters its manifest
    records, then ``overrides``."""
    from hift.deploy.backends import load_exported
    from hift.tracking.params import TrackerParams
    from hift.tracking.tracker import HiFTTracker

    backend = "onnxruntime" if backend == "auto" else backend
    if backend not in EXPORTED_BACKENDS:
        raise InputError(f"{folder}: an exported ONNX folder runs with --backend onnxruntime or int8 (or openvino, tensorrt), "
                         f"not {backend}")
    if backend == "tensorrt":  # the GPU's: its own checks of the extra and the device
        from hift.deploy.tensorrt import load_exported_tensorrt
        from hift.tracking.device import resolve_device

        runtime, stored = load_exported_tensorrt(folder, resolve_device(device))
    elif device not in ("auto", "cpu"):
        raise InputError(f"the {backend} backend runs on the CPU only here (use --device cpu)")
    elif backend == "openvino":
        from hift.deploy.openvino import load_exported_openvino

        runtime, stored = load_exported_openvino(folder, threads=threads)
    else:
        runtime, stored = load_exported(folder, int8=backend == "int8", threads=threads)
    tracker_params = TrackerParams().with_overrides(stored or {}, f"{folder} manifest")
    return HiFTTracker(params=tracker_params.with_overrides(overrides, where), backend=runtime)


def build_peer(name: str, files=None, threads: Optional[int] = None):
    """The peer tracker ``name`` (one of ``hift.tracking.peers.PEER_NAMES``) with its model files
    from ``files`` (a :class:`hift.tracking.peers.PeerFiles`; default: the environment variables);
    ``threads`` is for the nano3 onnxruntime backend."""
    from hift.tracking.peers import PeerFiles, create_peer

    return create_peer(name, files if files is not None else PeerFiles(), threads)


class TrackerMaker:
    """Builds the tracker ``name`` (``hift`` or a peer) for each sequence of a benchmark run, in this
    process or in a worker: it pickles without the tracker, which each process builds once for the
    trackers whose ``init`` restarts them (hift, nano3)."""

    REUSED = ("hift", "nano3")

    def __init__(self, name: str, weights=None, backend: str = DEFAULT_BACKEND, device: str = "auto",
                 params: Optional[Sequence[str]] = None, files=None, threads: Optional[int] = None):
        if name != "hift" and (weights or params):
            raise InputError(f"--{'weights' if weights else 'param'} is for --tracker hift, not {name}")
        self.name, self.weights, self.backend, self.device, self.params = name, weights, backend, device, params
        self.files, self.threads = files, threads
        self._tracker = None

    def __getstate__(self):
        return {**self.__dict__, "_tracker": None}

    def __call__(self):
        if self.name not in self.REUSED:
            return self._build()
        if self._tracker is None:  # one network; init() restarts the tracker on each sequence
            self._tracker = self._build()
        return self._tracker

    def _build(self):
        if self.name == "hift":
            # looked up at call time, so that a test may stand in for the factory
            import hift.factory as factory

            return factory.build_tracker(self.weights, backend=self.backend, device=self.device, params=self.params)
        return build_peer(self.name, self.files, self.threads)
