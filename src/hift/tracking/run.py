"""Running a tracker over a stream of frames, keeping what was tracked when something fails."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from hift.errors import FrameError, HiftError
from hift.tracking.boxes import check_init_box


@dataclass
class TrackRun:
    """Boxes (x, y, w, h) per frame, the first being the init box; scores (None for frame 0);
    seconds of the tracker's ``init``/``update`` per frame (0 for a skipped frame)."""

    boxes: List[Tuple[float, float, float, float]] = field(default_factory=list)
    scores: List[Optional[float]] = field(default_factory=list)
    seconds: List[float] = field(default_factory=list)
    tracker_seconds: float = 0.0
    wall_seconds: float = 0.0
    startup_seconds: float = 0.0  # the backend's one-time preparation (tuning), not in tracker_seconds
    skipped: List[int] = field(default_factory=list)
    error: Optional[FrameError] = None

    @property
    def frames(self) -> int:
        return len(self.boxes)

    @property
    def fps(self) -> float:
        """Frames per second of the tracker alone (init and updates, no decoding or writing)."""
        return self.frames / self.tracker_seconds if self.tracker_seconds > 0 else float("nan")


OnFrame = Callable[[int, Optional[np.ndarray], Tuple[float, ...]], None]


def startup_seconds(tracker) -> float:
    """Seconds ``tracker``'s backend has spent on one-time preparation so far (the fused backend's
    tuning and tracing at the first crop of a size); 0 for trackers without one."""
    return float(getattr(getattr(tracker, "backend", None), "startup_seconds", 0.0))


def run_tracker(tracker, frames: Iterable[Tuple[int, Union[np.ndarray, FrameError]]], init_box: Sequence[float],
                skip_bad_frames: bool = False, frame_name: Callable[[int], str] = str,
                on_frame: Optional[OnFrame] = None, check_init: bool = True,
                name_failures: bool = False) -> TrackRun:
    """Init ``tracker`` on the first frame with ``init_box`` and update it on every later frame:
    the one frame loop of ``hift track``, ``hift test``, ``hift bench`` and training validation.

    A frame that does not decode, or whose size differs from the first frame's, stops the run:
    ``run.error`` holds the reason and ``run.boxes`` what was tracked before it. With
    ``skip_bad_frames`` such a frame repeats the last box instead and its index is counted in
    ``run.skipped``, and ``on_frame`` gets None for its frame. The first frame must be good.
    ``check_init``: check ``init_box`` against the first frame as a user-given ``--init`` (off
    where the caller checked it already); ``name_failures``: a HiftError of the tracker itself is
    raised again with ``frame_name`` of its frame in front. A backend's one-time start-up is kept
    out of the per-frame times, in ``run.startup_seconds``.
    """
    run = TrackRun()
    startup_before = startup_seconds(tracker)
    start = time.perf_counter()
    first_shape = None
    for index, frame in frames:
        problem = _frame_problem(index, frame, first_shape, frame_name)
        if problem is not None:
            if first_shape is None or not skip_bad_frames:
                run.error = problem
                break
            run.skipped.append(index)
            _keep(run, run.boxes[-1], None, 0.0)
            if on_frame is not None:
                on_frame(index, None, run.boxes[-1])
            continue
        tick = time.perf_counter()
        try:
            box, score = _step(tracker, frame, init_box if first_shape is None else None, check_init)
        except HiftError as error:
            if not name_failures:
                raise
            raise type(error)(f"{frame_name(index)}: {error}") from None
        elapsed = time.perf_counter() - tick
        startup = startup_seconds(tracker) - startup_before
        _keep(run, box, score, elapsed - (startup - run.startup_seconds))
        run.startup_seconds = startup
        first_shape = first_shape or frame.shape[:2]
        if on_frame is not None:
            on_frame(index, frame, box)
    run.wall_seconds = time.perf_counter() - start
    return run


def _frame_problem(index: int, frame, first_shape, frame_name: Callable[[int], str]) -> Optional[FrameError]:
    """Why ``frame`` cannot be tracked (it did not decode, or its size is not the first frame's), or None."""
    if isinstance(frame, FrameError):
        return frame
    if first_shape is not None and frame.shape[:2] != first_shape:
        return FrameError(f"{frame_name(index)}: frame is {frame.shape[1]}x{frame.shape[0]}, the first frame "
                          f"{first_shape[1]}x{first_shape[0]}", index)
    return None


def _step(tracker, frame: np.ndarray, init_box: Optional[Sequence[float]], check_init: bool):
    """(box, score) of one frame: ``init`` with ``init_box`` on the first (score None), else ``update``."""
    if init_box is None:
        return tracker.update(frame)
    box = tuple(float(v) for v in init_box)
    if check_init:
        check_init_box(box, frame.shape)
    tracker.init(frame, box)
    return box, None


def _keep(run: TrackRun, box, score: Optional[float], seconds: float) -> None:
    run.boxes.append(tuple(box))
    run.scores.append(score)
    run.seconds.append(seconds)
    run.tracker_seconds += seconds


def format_boxes(boxes: Iterable[Sequence[float]], decimals: Optional[int] = None) -> str:
    """pysot result format: one ``x,y,w,h`` line per frame; full float precision unless
    ``decimals`` is given."""
    number = repr if decimals is None else (lambda v: f"{v:.{decimals}f}")
    return "".join(",".join(number(float(v)) for v in box) + "\n" for box in boxes)
