"""One sequence of a benchmark through one tracker: HiFT's first-frame box and the frame loop.

The first frame follows HiFT's test script (``tools/test.py``): the ground truth of frame 1 goes
through pysot's ``get_axis_aligned_bbox`` and back (:func:`axis_aligned_init_box`); the tracker is
initialised with that box and the first result line *is* that box. The clock covers
``init``/``update`` only, not reading the frame. Used by :mod:`hift.evaluation.experiment` in
this process and by :mod:`hift.evaluation.parallel` in workers.
"""

from __future__ import annotations

from typing import Callable, List, Optional, Sequence as Seq, Tuple

import numpy as np

from hift.errors import InputError
from hift.evaluation.benchmarks import Sequence
from hift.io.frames import read_image
from hift.tracking.base import Box, Tracker
from hift.tracking.run import run_tracker


def axis_aligned_init_box(region: Seq[float]) -> Box:
    """HiFT's first-frame box from a ground-truth region (4 values x,y,w,h or an 8-value polygon).

    pysot's ``get_axis_aligned_bbox`` gives (cx, cy, w, h) with cx = x + w / 2 for a box; HiFT's
    test script turns it into ``(cx - (w - 1) / 2, cy - (h - 1) / 2, w, h)``.
    """
    region = np.asarray(region, dtype=np.float64).ravel()
    if region.size == 8:
        xs, ys = region[0::2], region[1::2]
        cx, cy = float(np.mean(xs)), float(np.mean(ys))
        x1, x2, y1, y2 = xs.min(), xs.max(), ys.min(), ys.max()
        a1 = np.linalg.norm(region[0:2] - region[2:4]) * np.linalg.norm(region[2:4] - region[4:6])
        a2 = (x2 - x1) * (y2 - y1)
        s = np.sqrt(a1 / a2)
        w, h = float(s * (x2 - x1) + 1), float(s * (y2 - y1) + 1)
    elif region.size == 4:
        x, y, w, h = (float(v) for v in region)
        cx, cy = x + w / 2, y + h / 2
    else:
        raise InputError(f"a ground-truth region has 4 or 8 values, got {region.size}")
    return (cx - (w - 1) / 2, cy - (h - 1) / 2, w, h)


def first_box(sequence: Sequence) -> Box:
    """The init box of ``sequence``; a missing or empty first ground truth is an InputError."""
    gt = sequence.ground_truth[0]
    where = f"{sequence.annotation_path}:1" if sequence.annotation_path else f"{sequence.name} frame 1"
    if np.any(np.isnan(gt)):
        raise InputError(f"{where}: the ground truth of frame 1 is NaN, so the tracker cannot be initialised")
    if not (gt[2] > 0 and gt[3] > 0):
        raise InputError(f"{where}: the ground truth of frame 1 has size {gt[2]:g}x{gt[3]:g}, so the tracker cannot be initialised")
    return axis_aligned_init_box(gt)


def track_sequence(tracker: Tracker, sequence: Sequence,
                   on_frame: Optional[Callable[[], None]] = None) -> Tuple[List[Box], List[float]]:
    """Run ``tracker`` over ``sequence`` (:func:`hift.tracking.run.run_tracker`): its boxes
    (first = init box) and seconds per frame. A frame of another size than the first stops the run
    with a FrameError (some peers would fail deep inside OpenCV, others go on blindly)."""
    if len(sequence.frame_paths) != len(sequence):
        raise InputError(f"{sequence.name}: {len(sequence.frame_paths)} frames for {len(sequence)} ground-truth boxes")
    paths = sequence.frame_paths
    frames = ((index, read_image(path)) for index, path in enumerate(paths))
    run = run_tracker(tracker, frames, first_box(sequence), frame_name=lambda index: str(paths[index]),
                      on_frame=None if on_frame is None else (lambda index, frame, box: on_frame()),
                      check_init=False, name_failures=True)
    if run.error is not None:
        raise run.error
    return [tuple(float(v) for v in box) for box in run.boxes], run.seconds
