"""Run a tracker over a benchmark (one-pass evaluation) and write pysot-format result files.

Per sequence ``RESULTS/<dataset>/<tracker>/<seq>.txt`` (one ``x,y,w,h`` line per frame) and
``<seq>_time.txt`` (seconds per frame), each written atomically: the time file first, the result
last, so an existing result file means a finished sequence and ``resume`` can skip it.

The first frame follows HiFT's test script (``tools/test.py``): the ground truth of frame 1 goes
through pysot's ``get_axis_aligned_bbox`` (centre ``x + w / 2`` for an ``x, y, w, h`` box; the
area-preserving box for an 8-value polygon) and back with ``cx - (w - 1) / 2``; the tracker is
initialised with that box and the first result line *is* that box. For a 4-value box this is the
ground truth moved by half a pixel, exactly as in the published results. Timing also follows that
script: the clock covers ``init``/``update`` only, not reading the frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Union

from hift.errors import FrameError, HiftError
from hift.evaluation.benchmarks import Benchmark, Sequence
from hift.evaluation.sequence_run import axis_aligned_init_box, first_box, track_sequence  # noqa: F401
from hift.evaluation.results import parse_boxes, result_path, time_path, write_boxes, write_times
from hift.io.atomic import remove_stale_temporaries as remove_stale_files
from hift.tracking.base import Box, Tracker
from hift.tracking.run import startup_seconds


def is_finished(result_file: Path, n_frames: int) -> bool:
    """A result with one box per frame and its time file: nothing left to do for ``--resume``."""
    if not (result_file.is_file() and time_path(result_file).is_file()):
        return False
    try:
        return len(parse_boxes(result_file.read_text(), str(result_file), warn_nan=False)) == n_frames
    except (HiftError, OSError):
        return False


def remove_stale_temporaries(result_file: Path) -> List[Path]:
    """Delete the temporary files that a killed run left for this result and its time file.

    :mod:`hift.io.atomic` writes a temporary file beside the target; a SIGKILL during that write
    leaves one behind. Only those whose writer is gone are removed: another ``hift test`` writing
    into the same folder keeps its own (:func:`hift.io.atomic.stale_temporaries`).
    """
    removed = []
    for stem in (result_file.stem, time_path(result_file).stem):
        removed += remove_stale_files(result_file.parent, stem)
    return removed


@dataclass
class RunSummary:
    """What one ``hift test`` run did."""

    dataset: str
    tracker: str
    results_dir: Path
    run: List[str] = field(default_factory=list)
    skipped: List[str] = field(default_factory=list)
    frames: int = 0
    seconds: float = 0.0
    startup_seconds: float = 0.0  # the backend's one-time preparation, not in ``seconds`` (in-process runs)

    @property
    def fps(self) -> Optional[float]:
        """Frames per second over the sequences run now (tracking time only)."""
        return self.frames / self.seconds if self.seconds > 0 else None

    def line(self) -> str:
        fps = "-" if self.fps is None else f"{self.fps:.1f}"
        return (f"{self.tracker} on {self.dataset}: {len(self.run)} sequences run, {len(self.skipped)} skipped "
                f"(finished), {self.frames} frames, mean FPS {fps}"
                + (f" (start-up {self.startup_seconds:.1f} s apart)" if self.startup_seconds else "")
                + f"; results in {self.results_dir}")


def run_benchmark(make_tracker: Callable[[], Tracker], benchmark: Benchmark, results_dir: Union[str, Path],
                  tracker_name: str, resume: bool = False, progress: bool = True, workers: int = 1,
                  threads: Optional[int] = None, records=None) -> RunSummary:
    """Track every sequence of ``benchmark`` and write its result and time files.

    ``make_tracker`` is called once per sequence (it may return the same object each time).
    With ``resume``, sequences whose result is complete are skipped. With ``workers`` > 1 the
    sequences run in that many processes of ``threads`` threads each
    (:mod:`hift.evaluation.parallel`; ``make_tracker`` must then pickle), writing the same boxes.
    """
    out_dir = Path(results_dir) / benchmark.name / tracker_name
    summary = RunSummary(benchmark.name, tracker_name, out_dir)
    for sequence in benchmark.sequences:  # a NaN or empty first box fails now, not hours into the run
        first_box(sequence)
    todo = []
    for sequence in benchmark.sequences:
        target = result_path(results_dir, benchmark.name, tracker_name, sequence.name)
        if resume and is_finished(target, len(sequence)):
            summary.skipped.append(sequence.name)
        else:
            remove_stale_temporaries(target)
            todo.append(sequence)

    def finished(sequence: Sequence, boxes: List[Box], seconds: List[float]) -> None:
        target = result_path(results_dir, benchmark.name, tracker_name, sequence.name)
        write_times(time_path(target), seconds)
        try:
            write_boxes(target, boxes)
        except BaseException:  # no time file without its result (a full disk, an interrupt)
            if not is_finished(target, len(boxes)):
                time_path(target).unlink(missing_ok=True)
            raise
        if records is not None:  # after the result is in place: the run record names its run
            records.finished(sequence.name)
        summary.run.append(sequence.name)
        summary.frames += len(boxes)
        summary.seconds += float(sum(seconds))

    if records is not None:  # the run record is in place before anything is tracked (hift.io.run_records)
        records.begin()
    label = f"{tracker_name} on {benchmark.name}"
    if workers > 1 and len(todo) > 1:
        from hift.evaluation.parallel import threads_per_worker, track_in_workers

        track_in_workers(make_tracker, todo, workers, threads_per_worker(workers, threads), finished, label, progress)
        summary.run.sort(key=[s.name for s in todo].index)  # finished in any order; reported in the benchmark's
        return summary
    _track_in_process(make_tracker, todo, finished, summary, label, progress)
    return summary


def _track_in_process(make_tracker: Callable[[], Tracker], todo: List[Sequence], finished: Callable,
                      summary: RunSummary, label: str, progress: bool) -> None:
    """Track the sequences of ``todo`` one after another in this process, ``finished`` after each;
    the backends' one-time start-up goes into ``summary.startup_seconds``, not the time files."""
    from tqdm import tqdm

    total = tqdm(todo, desc=label, unit="seq", disable=not progress, position=0, dynamic_ncols=True)
    for sequence in total:
        total.set_postfix_str(sequence.name)
        with tqdm(total=len(sequence), desc=sequence.name, unit="frame", leave=False,
                  disable=not progress, position=1, dynamic_ncols=True) as bar:
            try:
                tracker = make_tracker()
                startup_before = startup_seconds(tracker)
                boxes, seconds = track_sequence(tracker, sequence, lambda: bar.update(1))
                summary.startup_seconds += startup_seconds(tracker) - startup_before
            except FrameError as error:
                raise FrameError(f"{sequence.name}: {error}", error.index) from None
            except HiftError as error:
                raise type(error)(f"{sequence.name}: {error}") from None
        finished(sequence, boxes, seconds)
    total.close()
