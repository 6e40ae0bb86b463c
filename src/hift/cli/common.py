"""Helpers shared by the command modules: threads and shared options (trackers are built by
:mod:`hift.factory`)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import List, Optional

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


BACKEND_HELP = ("auto (default: the fastest of fused, onnxruntime and openvino measured here, cached), fused "
                "(the exact fast path), eager (plain PyTorch), onnxruntime, openvino, int8, or tensorrt (a CUDA GPU)")


def add_backend_argument(parser, hift_only: bool = False) -> None:
    """``--backend``: how the HiFT network runs (:data:`BACKEND_HELP`); ``hift_only`` where peers are run too."""
    parser.add_argument("--backend", default="auto", help=("hift only: " if hift_only else "") + BACKEND_HELP)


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


def short_name(source: str) -> str:
    """What plots and their files call a source: the sequence folder's name for ``.../Gull2/img``
    (or ``.../Gull2``), a video's name without its suffix; never the whole path."""
    path = Path(source)
    if path.name.lower() in ("img", "imgs", "images", "frames") and path.parent.name:
        return path.parent.name
    return path.stem if path.suffix else (path.name or str(source))


def output_stem(source) -> str:
    """The file name (without suffix) that an output folder gives the results of ``source``:
    :func:`short_name` of a path, ``camera0`` for camera 0, the last part of a stream URL's path
    (``rtsp://host/live/cam1`` -> ``cam1``, its host when the path is empty); characters a file name
    cannot hold (separators, control characters) become ``_``."""
    from hift.io.frames import is_stream_url

    text = str(source)
    if text.isdigit():
        stem = f"camera{int(text)}"
    elif is_stream_url(text):
        rest = text.partition("://")[2].split("?")[0].split("#")[0]
        parts = [part for part in rest.split("/") if part]
        stem = Path(parts[-1]).stem if len(parts) > 1 else (parts[0] if parts else "")
    else:
        stem = short_name(os.path.abspath(text))
    stem = re.sub(r"[\\/:\x00-\x1f\x7f]", "_", stem).strip()
    return stem if stem.strip(".") else "source"


def unique_names(values, flag: str) -> List[str]:
    """The names of a comma list (``--tracker a,b``) in order; a name given twice is an
    InputError naming ``flag`` (each name gets its own output)."""
    seen: List[str] = []
    for name in values or ():
        if name in seen:
            raise InputError(f"{flag}: {name} is named twice; name each once")
        seen.append(name)
    return seen
