"""Helpers shared by the command modules: threads and shared options (trackers are built by
:mod:`hift.factory`)."""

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
