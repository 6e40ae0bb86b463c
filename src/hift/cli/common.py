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


def add_tracker_param_argument(parser) -> None:
    """``--param NAME=VALUE`` (repeatable): override a tracker parameter of the checkpoint."""
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="hift only: set a tracker parameter (" + ", ".join(_tracker_param_names()) + "), over "
                             "the checkpoint's own (the published values when it has none); may repeat")


def _tracker_param_names():
    from dataclasses import fields

    from hift.tracking.params import TrackerParams

    return [f.name for f in fields(TrackerParams) if f.name not in ("exemplar_size", "instance_size")]


def add_segments_argument(parser) -> None:
    """``--segments K``: OTB's temporal robustness evaluation instead of one pass per sequence."""
    parser.add_argument("--segments", type=int, metavar="K",
                        help="temporal robustness evaluation (OTB's TRE): K runs per sequence, starting at frames "
                             "1, n/K + 1, 2n/K + 1, ... and going to the end; results and scores under "
                             "RESULTS/<dataset>_TRE<K>/, one row per run")


def load_benchmark_for(dataset: str, root, sequences, segments: Optional[int], frames: bool):
    """The benchmark of ``--dataset/--root/--sequences``, split into TRE runs when ``--segments`` is given."""
    from hift.evaluation.benchmarks import load_benchmark, temporal_segments

    benchmark = load_benchmark(dataset, root, sequences, frames=frames)
    return temporal_segments(benchmark, segments) if segments is not None else benchmark


def parse_params(items) -> dict:
    """``["window_influence=0.5", ...]`` -> {"window_influence": "0.5"} (values checked later)."""
    overrides = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise InputError(f"--param: expected NAME=VALUE, got {item!r}")
        overrides[name.strip()] = value.strip()
    return overrides


def build_hift_tracker(weights: Optional[str], device: str = "auto", backend: str = "auto", params=None):
    """A HiFTTracker for a checkpoint path (or the shipped default) on ``device``, with the
    checkpoint's tracker parameters and the ``--param`` overrides ``params``, run by ``backend``
    (the commands' default: auto, the fastest measured here)."""
    from hift.deploy.backends import is_exported_folder, make_backend
    from hift.tracking.tracker import HiFTTracker, load_for_tracking

    if weights and is_exported_folder(weights):
        return _exported_tracker(weights, device, backend, params)
    model, tracker_params, torch_device = load_for_tracking(resolve_weights(weights), device,
                                                            parse_params(params), "--param")
    return HiFTTracker(params=tracker_params, backend=make_backend(backend, model, torch_device))


def _exported_tracker(folder: str, device: str, backend: str, params):
    """The tracker of a folder ``hift export --format onnx`` wrote: its graphs by onnxruntime, with
    the tracker parameters its manifest records, then ``--param``."""
    from hift.deploy.backends import load_exported
    from hift.tracking.params import TrackerParams
    from hift.tracking.tracker import HiFTTracker

    backend = "onnxruntime" if backend == "auto" else backend
    if backend not in ("onnxruntime", "int8", "openvino"):
        raise InputError(f"{folder}: an exported ONNX folder runs with --backend onnxruntime or int8 (or openvino), not {backend}")
    if device not in ("auto", "cpu"):
        raise InputError(f"the {backend} backend runs on the CPU only here (use --device cpu)")
    if backend == "openvino":
        from hift.deploy.openvino import load_exported_openvino

        runtime, stored = load_exported_openvino(folder)
    else:
        runtime, stored = load_exported(folder, int8=backend == "int8")
    tracker_params = TrackerParams().with_overrides(stored or {}, f"{folder} manifest")
    return HiFTTracker(params=tracker_params.with_overrides(parse_params(params), "--param"), backend=runtime)
