"""How many cores are free for inference threads, read from ``/proc/stat`` (no dependencies).

Threads beside other programs: OpenVINO's CPU plugin pins each inference thread to one core while
it infers (``ENABLE_CPU_PINNING``, on by default: on the 2-core EPYC the calling thread ran on core
0 only and its worker on core 1 only, as ``/proc`` showed during inference) and splits every layer
over the threads, starting the next when the last is done. Beside busy programs a pinned thread
waits for its own core even when the other one is free, and every layer waits for that thread
(BENCHMARKS.md S22 times the search step each way). So
:func:`hift.deploy.openvino.compile_settings` turns pinning off, and :func:`threads_beside_load`
gives OpenVINO no more inference threads than :func:`free_cores` finds (the cores this process may
use that are idle or running only niced work, over :data:`FREE_CORES_WINDOW_S` at start; one
reading serves every backend built within :data:`FREE_CORES_REUSE_S`, :func:`recent_free_cores`), at least
one: on a quiet machine the requested count; beside busy programs one thread, which waits for no
partner.
"""

from __future__ import annotations

import os
import time
from typing import Callable, Dict, Optional, Tuple

# How long free_cores watches /proc/stat: long enough for a few scheduler ticks per core (USER_HZ is
# 100), short against the start-up.
FREE_CORES_WINDOW_S = 0.12
# One reading serves the backends a start-up builds (auto's candidates, then the chosen one; a list
# of trackers), each of which would otherwise wait the window again; a backend built later reads anew.
FREE_CORES_REUSE_S = 30.0
_last_reading: Optional[Tuple[float, Optional[float]]] = None  # (monotonic time, free cores)


def cpu_ticks(stat_text: str, cpus: Optional[set] = None) -> Tuple[Dict[int, int], Dict[int, int]]:
    """({cpu: free ticks}, {cpu: total ticks}) from the text of ``/proc/stat``, for the CPUs in
    ``cpus`` (all when None). Free is idle + iowait + nice: time of niced (background) processes
    counts as free, since a process at nice 0 takes that core from them whenever it runs. Columns:
    user nice system idle iowait irq softirq steal (guest time is already inside user)."""
    free, total = {}, {}
    for line in stat_text.splitlines():
        fields = line.split()
        if not fields or not fields[0].startswith("cpu") or fields[0] == "cpu" or len(fields) < 9:
            continue
        cpu = int(fields[0][3:])
        if cpus is not None and cpu not in cpus:
            continue
        user, nice, system, idle, iowait, irq, softirq, steal = (int(value) for value in fields[1:9])
        free[cpu] = idle + iowait + nice
        total[cpu] = user + nice + system + idle + iowait + irq + softirq + steal
    return free, total


def free_cores(window_s: float = FREE_CORES_WINDOW_S, read_stat: Optional[Callable[[], str]] = None,
               sleep: Callable[[float], None] = time.sleep, own_seconds: Callable[[], float] = time.process_time,
               cpus: Optional[set] = None) -> Optional[float]:
    """How many of the cores this process may use (``sched_getaffinity``) were free over the next
    ``window_s`` seconds (:func:`cpu_ticks`; this process's own CPU time in the window, e.g. a
    frame reader thread, counts as free too when it runs at nice 0). None where ``/proc/stat``
    cannot be read (not Linux): then nothing is reduced."""
    if read_stat is None:
        def read_stat():
            with open("/proc/stat") as handle:
                return handle.read()
    if cpus is None:
        cpus = set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    try:
        before, own_before = cpu_ticks(read_stat(), cpus), own_seconds()
        sleep(window_s)
        after, own_after = cpu_ticks(read_stat(), cpus), own_seconds()
    except (OSError, ValueError):
        return None
    cores = sorted(set(before[1]) & set(after[1]))
    total = sum(after[1][cpu] - before[1][cpu] for cpu in cores)
    if not cores or total <= 0:
        return None
    free = sum(after[0][cpu] - before[0][cpu] for cpu in cores)
    own_ticks = (own_after - own_before) * _ticks_per_second() if _nice_level() <= 0 else 0.0
    return min(float(len(cores)), len(cores) * (free + own_ticks) / total)


def recent_free_cores(max_age_s: float = FREE_CORES_REUSE_S, measure: Optional[Callable[[], Optional[float]]] = None,
                      clock: Callable[[], float] = time.monotonic) -> Optional[float]:
    """:func:`free_cores` (or ``measure()``), measured at most once per ``max_age_s`` seconds in
    this process: a reading younger than that is returned again."""
    global _last_reading
    now = clock()
    if _last_reading is None or now - _last_reading[0] > max_age_s:
        _last_reading = (now, (measure or free_cores)())
    return _last_reading[1]


def _ticks_per_second() -> float:
    """The unit of ``/proc/stat`` (USER_HZ, 100 on Linux)."""
    try:
        return float(os.sysconf("SC_CLK_TCK"))
    except (AttributeError, ValueError, OSError):
        return 100.0


def _nice_level() -> int:
    """This process's nice value (0 where it cannot be read)."""
    try:
        return os.nice(0)
    except (AttributeError, OSError):
        return 0


def threads_beside_load(threads: int, free: Optional[float]) -> int:
    """OpenVINO inference threads for ``threads`` asked when ``free`` cores are free (module
    docstring): ``threads`` when free is unknown (None) or at least ``threads - 0.5``, else the free
    cores rounded to the nearest whole one, at least one."""
    threads = max(1, int(threads))
    if free is None or free >= threads - 0.5:
        return threads
    return max(1, min(threads, int(free + 0.5)))
