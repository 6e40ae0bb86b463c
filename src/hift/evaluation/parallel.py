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

import contextlib
import os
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


def _worker_main(connection, make_tracker: Callable, threads: int, number: int) -> None:
    """A worker: track each sequence the parent sends until it sends None or goes away."""
    # Only the parent stops a run. Ctrl-C, timeout, Slurm and systemd signal the whole process
    # group; a worker dying from that signal could leave a half-sent message behind, so workers
    # ignore it and the parent kills them once it has kept what is finished.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _limit_threads(threads)
    _worker.update(make_tracker=make_tracker, threads=threads, connection=connection, number=number)
    try:
        while True:
            sequence = connection.recv()
            if sequence is None:
                return
            connection.send(("done", _track_in_worker(sequence)))
    except (EOFError, BrokenPipeError, ConnectionResetError):
        return  # the parent is gone: nothing is waiting for the boxes


def _track_in_worker(sequence: Sequence):
    """Track one sequence in a worker; errors come back as (kind, message, frame index), because
    an exception class with its own constructor may not survive the trip between processes."""
    from hift.evaluation.sequence_run import track_sequence

    connection = _worker["connection"]
    pending, last = [0], [time.monotonic()]

    def on_frame():
        pending[0] += 1
        now = time.monotonic()
        if now - last[0] >= _PROGRESS_INTERVAL_S:
            connection.send(("progress", pending[0]))
            pending[0], last[0] = 0, now

    try:
        tracker = _worker["make_tracker"]()
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(_worker["threads"])
        boxes, seconds = track_sequence(tracker, sequence, on_frame)
    except FrameError as error:
        return sequence.name, None, ("frame", str(error), error.index)
    except HiftError as error:
        return sequence.name, None, ("input" if isinstance(error, InputError) else "runtime", str(error), None)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        raise
    except Exception:  # a bug: its traceback, as text, for the parent to raise
        import traceback

        return sequence.name, None, ("bug", traceback.format_exc(), None)
    connection.send(("progress", pending[0]))
    return sequence.name, (boxes, seconds), None


def _raise_worker_error(name: str, error) -> None:
    kind, message, index = error
    if kind == "frame":
        raise FrameError(f"{name}: {message}", index)
    if kind == "bug":
        raise RuntimeError(f"{name}: a worker failed:\n{message}")
    raise (InputError if kind == "input" else HiftError)(f"{name}: {message}")


# --- parent side -----------------------------------------------------------------------------

_STOP_WAIT_S = 5.0  # how long a worker that was told to stop may take before it is killed


class _Worker:
    """One worker process and the parent's end of its pipe."""

    def __init__(self, context, make_tracker: Callable, threads: int, number: int):
        self.number = number
        self.connection, child = context.Pipe()
        self.process = context.Process(target=_worker_main, args=(child, make_tracker, threads, number),
                                       name=f"hift-worker-{number + 1}", daemon=True)
        self.process.start()
        child.close()  # the worker holds the only other end: its death reads as end of file here
        self.sequence: Optional[Sequence] = None

    def give(self, sequence: Optional[Sequence]) -> None:
        self.sequence = sequence
        with contextlib.suppress(OSError):  # a worker already gone is reported by its pipe
            self.connection.send(sequence)

    def receive(self):
        """The worker's next message; a HiftError when it died (killed from outside, out of memory)."""
        try:
            return self.connection.recv()
        except (EOFError, OSError):
            self.process.join(_STOP_WAIT_S)
            name = self.sequence.name if self.sequence is not None else "a sequence"
            raise HiftError(f"{name}: worker {self.number + 1} ended unexpectedly (exit code "
                            f"{self.process.exitcode}) while tracking it") from None

    def stop(self, kill: bool) -> None:
        """End the process: at once with ``kill``, else after the None it was sent (killed if it lingers)."""
        if not kill:
            self.process.join(_STOP_WAIT_S)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(_STOP_WAIT_S)
        self.connection.close()


def track_in_workers(make_tracker: Callable, sequences: List[Sequence], workers: int, threads: int,
                     on_done: Callable[[Sequence, list, list], None], label: str, progress: bool = True) -> None:
    """Track ``sequences`` in ``workers`` spawned processes, ``threads`` threads each, calling
    ``on_done(sequence, boxes, seconds)`` in this process as each finishes (longest first).

    ``make_tracker`` must pickle (a module-level class or function). A failing sequence stops the
    run with its error, a worker that dies too. Ctrl-C or SIGTERM (to this process or to its whole
    process group) kills the workers at once; only this process writes files, so what is written
    is what finished.
    """
    import multiprocessing
    from multiprocessing.connection import wait

    from tqdm import tqdm

    context = multiprocessing.get_context("spawn")
    by_name = {s.name: s for s in sequences}
    order = sorted(sequences, key=lambda s: (-len(s), s.name))  # longest first: the shares end together
    workers = max(1, min(workers, len(order)))
    total = tqdm(total=len(order), desc=label, unit="seq", disable=not progress, position=0, dynamic_ncols=True)
    lines = [tqdm(total=0, desc=f"worker {k + 1}", unit="frame", disable=not progress, position=k + 1,
                  leave=False, dynamic_ncols=True) for k in range(workers)]
    started: List[_Worker] = []
    finished = False
    try:
        for number in range(workers):
            started.append(_Worker(context, make_tracker, threads, number))
        todo = list(order)
        for worker in started:
            _give_next(worker, todo, lines)
        busy = {worker.connection: worker for worker in started if worker.sequence is not None}
        while busy:
            for connection in wait(list(busy), timeout=_PROGRESS_INTERVAL_S):
                worker = busy[connection]
                kind, payload = worker.receive()
                if kind == "progress":
                    lines[worker.number].update(payload)
                    continue
                name, outcome, error = payload
                if error is not None:
                    _raise_worker_error(name, error)
                on_done(by_name[name], *outcome)
                total.update(1)
                _give_next(worker, todo, lines)
                if worker.sequence is None:
                    del busy[connection]
        finished = True
    finally:
        for worker in started:
            worker.stop(kill=not finished)
        for line in lines:
            line.close()
        total.close()


def _give_next(worker: _Worker, todo: List[Sequence], lines) -> None:
    """Send ``worker`` the next sequence of ``todo`` (None, its signal to end, when none is left)."""
    sequence = todo.pop(0) if todo else None
    worker.give(sequence)
    if sequence is not None:
        line = lines[worker.number]
        line.reset(total=len(sequence))
        line.set_description_str(f"worker {worker.number + 1}: {sequence.name}", refresh=False)
