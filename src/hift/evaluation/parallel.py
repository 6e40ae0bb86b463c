"""Splitting a benchmark run over processes (``hift test --workers N``) and machines (``--shard K/N``).

Each sequence is tracked by a fresh ``init`` and written to its own result and time files, so the
order in which sequences run, and which process runs them, does not change a single byte of the
boxes: ``--workers N`` and the N shards of ``--shard`` write the same box files as one process
(the time files hold measured seconds, which differ from run to run anyway).

Worker processes are started with ``spawn`` (a forked PyTorch or OpenMP runtime may hang) and
each runs with ``threads`` CPU threads, by default the usable cores divided by the workers, so
that N workers do not fight over the cores. Every worker reports its frames to the parent, which
draws one progress line per worker under the line of the whole run.
"""

from __future__ import annotations

import os
import queue as queue_module
import signal
import sys
import time
from dataclasses import replace
from typing import Callable, List, Optional, Tuple

from hift.errors import FrameError, HiftError, InputError
from hift.evaluation.benchmarks import Benchmark, Sequence

_PROGRESS_INTERVAL_S = 0.2


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


def threads_per_worker(workers: int, threads: Optional[int] = None) -> int:
    """``threads`` when given, else the usable cores shared out over ``workers`` (at least 1)."""
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if threads is not None:
        if threads < 1:
            raise InputError(f"--threads must be at least 1, got {threads}")
        return threads
    return max(1, usable_cores() // workers)


def parse_shard(text: str) -> Tuple[int, int]:
    """``"K/N"`` -> (K, N) with 1 <= K <= N; anything else is an InputError."""
    index, sep, count = str(text).partition("/")
    try:
        k, n = int(index), int(count)
    except ValueError:
        k = n = 0
    if not sep or n < 1 or not 1 <= k <= n:
        raise InputError(f"--shard: expected K/N with 1 <= K <= N (e.g. 1/4), got {text!r}")
    return k, n


def shard_names(names: List[str], index: int, count: int) -> List[str]:
    """The ``index``-th (1-based) of ``count`` disjoint shares of ``names``: the names sorted, then
    dealt out in turn. The same names give the same shares on every machine, whatever their order."""
    mine = set(sorted(set(names))[index - 1::count])
    return [n for n in names if n in mine]


def shard_benchmark(benchmark: Benchmark, index: int, count: int) -> Benchmark:
    """``benchmark`` with only the sequences of shard ``index`` of ``count``."""
    keep = set(shard_names([s.name for s in benchmark.sequences], index, count))
    sequences = [s for s in benchmark.sequences if s.name in keep]
    return replace(benchmark, sequences=sequences, complete=benchmark.complete and count == 1)


# --- worker side -----------------------------------------------------------------------------

_worker: dict = {}


def _limit_threads(threads: int) -> None:
    for variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[variable] = str(threads)  # read by PyTorch and NumPy when first imported
    import cv2

    cv2.setNumThreads(threads)


def _start_worker(make_tracker: Callable, threads: int, messages, counter) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and ends the workers
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _limit_threads(threads)
    with counter.get_lock():
        number = counter.value
        counter.value += 1
    _worker.update(make_tracker=make_tracker, threads=threads, messages=messages, number=number)


def _track_in_worker(sequence: Sequence):
    """Track one sequence in a worker; errors come back as (kind, message, frame index), because
    an exception class with its own constructor may not survive the trip between processes."""
    from hift.evaluation.sequence_run import track_sequence

    messages, number = _worker["messages"], _worker["number"]
    pending, last = [0], [time.monotonic()]

    def on_frame():
        pending[0] += 1
        now = time.monotonic()
        if now - last[0] >= _PROGRESS_INTERVAL_S:
            messages.put((number, sequence.name, len(sequence), pending[0]))
            pending[0], last[0] = 0, now

    try:
        tracker = _worker["make_tracker"]()
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(_worker["threads"])
        messages.put((number, sequence.name, len(sequence), 0))
        boxes, seconds = track_sequence(tracker, sequence, on_frame)
    except FrameError as error:
        return sequence.name, None, ("frame", str(error), error.index)
    except HiftError as error:
        return sequence.name, None, ("input" if isinstance(error, InputError) else "runtime", str(error), None)
    messages.put((number, sequence.name, len(sequence), pending[0]))
    return sequence.name, (boxes, seconds), None


def _raise_worker_error(name: str, error) -> None:
    kind, message, index = error
    if kind == "frame":
        raise FrameError(f"{name}: {message}", index)
    raise (InputError if kind == "input" else HiftError)(f"{name}: {message}")


# --- parent side -----------------------------------------------------------------------------

def track_in_workers(make_tracker: Callable, sequences: List[Sequence], workers: int, threads: int,
                     on_done: Callable[[Sequence, list, list], None], label: str, progress: bool = True) -> None:
    """Track ``sequences`` in ``workers`` spawned processes, ``threads`` threads each, calling
    ``on_done(sequence, boxes, seconds)`` in this process as each finishes (longest first).

    ``make_tracker`` must pickle (a module-level class or function). A failing sequence stops the
    run with its error; Ctrl-C or SIGTERM ends the workers and leaves only finished files.
    """
    import multiprocessing

    from tqdm import tqdm

    context = multiprocessing.get_context("spawn")
    messages = context.Queue()
    counter = context.Value("i", 0)
    by_name = {s.name: s for s in sequences}
    order = sorted(sequences, key=lambda s: (-len(s), s.name))  # longest first: the shares end together
    workers = max(1, min(workers, len(order)))
    total = tqdm(total=len(order), desc=label, unit="seq", disable=not progress, position=0, dynamic_ncols=True)
    lines = [tqdm(total=0, desc=f"worker {k + 1}", unit="frame", disable=not progress, position=k + 1,
                  leave=False, dynamic_ncols=True) for k in range(workers)]
    current: List[Optional[str]] = [None] * workers
    pool = context.Pool(workers, _start_worker, (make_tracker, threads, messages, counter))
    try:
        pending = [pool.apply_async(_track_in_worker, (s,)) for s in order]
        while pending:
            _show_progress(messages, lines, current)
            still = []
            for job in pending:
                if not job.ready():
                    still.append(job)
                    continue
                name, outcome, error = job.get()
                if error is not None:
                    _raise_worker_error(name, error)
                on_done(by_name[name], *outcome)
                total.update(1)
            pending = still
        pool.close()
    except BaseException:
        pool.terminate()  # a worker killed mid-write leaves a temporary file, never a result
        raise
    finally:
        pool.join()
        for line in lines:
            line.close()
        total.close()


def _show_progress(messages, lines, current: List[Optional[str]]) -> None:
    """Move the worker lines by what the workers reported in the last moment (``current``: the
    sequence each line shows)."""
    try:
        item = messages.get(timeout=_PROGRESS_INTERVAL_S / 2)
    except queue_module.Empty:
        return
    while True:
        number, name, frames, done = item
        slot = number % len(lines)
        line = lines[slot]
        if current[slot] != name:
            current[slot] = name
            line.reset(total=frames)
            line.set_description_str(f"worker {number + 1}: {name}", refresh=False)
        line.update(done)
        try:
            item = messages.get_nowait()
        except queue_module.Empty:
            return
