"""``--backend auto``: the backend measured fastest on this machine for this model.

Which engine runs a network fastest depends on the CPU, the thread count and the network (on a
2-core EPYC onnxruntime and OpenVINO ran the depth-wise default model several times faster than
the fused path; on an AVX-512 Xeon the fused path led). So ``auto`` measures, once per machine
and architecture, the search step of each installed candidate (:data:`CANDIDATES`: fused always,
onnxruntime and openvino when their extras are installed), interleaved call by call, least
time of :data:`MEASURE_ROUNDS` (other work on the machine only adds time), and caches the choice
in ``$HIFT_CACHE_DIR/backend_choice.json`` keyed like the convolution algorithms (CPU model,
torch, threads) plus the model's architecture (class and config: weights do not change the
speed) and the candidate set. One line on stderr says which
backend was chosen. An explicit ``--backend`` never comes here. On a GPU, ``auto`` is ``fused``.

Threads beside other programs: OpenVINO's CPU plugin pins each inference thread to one core while
it infers (``ENABLE_CPU_PINNING``, on by default: on the 2-core EPYC the calling thread ran on core
0 only and its worker on core 1 only, as ``/proc`` showed during inference) and splits every layer
over the threads, starting the next when the last is done. Beside busy programs a pinned thread
waits for its own core even when the other one is free, and every layer waits for that thread
(BENCHMARKS.md S22 times the search step each way). So
:func:`hift.deploy.openvino.compile_settings` turns pinning off, and :func:`threads_beside_load`
gives OpenVINO no more inference threads than :func:`free_cores` finds (the cores this process may
use that are idle or running only niced work, over :data:`FREE_CORES_WINDOW_S` at start), at least
one: on a quiet machine the requested count; beside busy programs one thread, which waits for no
partner.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import torch

from hift.deploy.tuning_cache import StartupNotice, cache_dir, machine_key, model_fingerprint, read_cache, update_cache
from hift.errors import HiftError

CANDIDATES = ("fused", "onnxruntime", "openvino")
CHOICE_FILE = "backend_choice.json"
MEASURE_ROUNDS = 5
# Bump when the measurement changes meaning (older choices are then measured again).
CHOICE_VERSION = 1
# How long free_cores watches /proc/stat: long enough for a few scheduler ticks per core (USER_HZ is
# 100), short against the start-up.
FREE_CORES_WINDOW_S = 0.12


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


def installed_candidates() -> List[str]:
    """The candidates whose packages are installed here, in :data:`CANDIDATES` order."""
    names = ["fused"]
    try:
        import onnx  # noqa: F401  (the export needs it for both engines)
    except ImportError:
        return names
    try:
        import onnxruntime  # noqa: F401
        names.append("onnxruntime")
    except ImportError:
        pass
    from hift.deploy.openvino import openvino_available

    if openvino_available():
        names.append("openvino")
    return names


def architecture_key(model: torch.nn.Module) -> str:
    """The model's architecture: its class and config (the weights do not change the speed, so
    every checkpoint of one architecture shares one measurement); the fingerprint of config and
    weights for a model without a config."""
    config = getattr(model, "config", None)
    return f"{type(model).__name__} {config!r}" if config is not None else f"model {model_fingerprint(model)}"


def choice_key(model: torch.nn.Module, device: torch.device, candidates: List[str]) -> str:
    """What a choice depends on: machine and threads, how idle threads wait (spinning engines
    rank differently), the architecture, the candidates measured."""
    waiting = ",".join(f"{name}={os.environ.get(name, '')}" for name in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT"))
    return (f"v{CHOICE_VERSION} | {machine_key(device)} | {waiting} | {architecture_key(model)}"
            f" | candidates {' '.join(candidates)}")


def _probe_patches(exemplar_size: int = 127, instance_size: int = 287) -> Tuple[np.ndarray, np.ndarray]:
    """A fixed template and search crop (uint8 BGR) to time the backends on."""
    rng = np.random.default_rng(0)
    return (rng.integers(0, 256, (exemplar_size, exemplar_size, 3), dtype=np.uint8),
            rng.integers(0, 256, (instance_size, instance_size, 3), dtype=np.uint8))


def time_search_steps(backends: Dict[str, object], rounds: int = MEASURE_ROUNDS) -> Dict[str, float]:
    """{name: least seconds of one ``predict``} over ``rounds`` interleaved calls per backend,
    after a first untimed call each (the fused backend tunes there)."""
    template, search = _probe_patches()
    for backend in backends.values():
        backend.set_template(backend.template(template))
        backend.predict(search)
    best = {name: float("inf") for name in backends}
    for _ in range(rounds):
        for name, backend in backends.items():
            start = time.perf_counter()
            backend.predict(search)
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def choose_backend(model: torch.nn.Module, device, make: Callable[[str], object],
                   measure: Callable[[Dict[str, object]], Dict[str, float]] = time_search_steps,
                   candidates: Optional[List[str]] = None, stream=None) -> Tuple[str, Optional[object]]:
    """(name, backend or None) of the fastest candidate for ``model`` on ``device``.

    ``make(name)`` builds a candidate; ``measure`` times them (:func:`time_search_steps`; tests
    give a fake). The choice is cached (module docstring); when it was measured now the winning
    backend itself is returned (no second construction), else None. Says the choice in one line."""
    device = torch.device(device)
    stream = stream or sys.stderr
    if device.type != "cpu":
        return "fused", None
    candidates = list(candidates or installed_candidates())
    path, key = cache_dir() / CHOICE_FILE, choice_key(model, device, candidates)
    cached = read_cache(path).get(key)
    if isinstance(cached, dict) and cached.get("backend") in candidates:
        print(f"hift: backend auto: {cached['backend']} (measured fastest on this CPU for this model; "
              "--backend NAME chooses another)", file=stream, flush=True)
        return cached["backend"], None
    if len(candidates) == 1:
        return candidates[0], None
    StartupNotice(stream)(f"timing the backends ({', '.join(candidates)})")
    backends = {}
    for name in candidates:
        try:
            backends[name] = make(name)
        except HiftError as error:  # e.g. a network the ONNX export refuses: not a candidate then
            print(f"hift: backend auto: {name} left out ({error})", file=stream, flush=True)
    if len(backends) == 1:
        return next(iter(backends)), next(iter(backends.values()))
    seconds = measure(backends)
    best = min(seconds, key=seconds.get)
    update_cache(path, key, {"backend": best, "ms": {name: round(1e3 * value, 3) for name, value in seconds.items()}})
    times = ", ".join(f"{name} {1e3 * value:.1f} ms" for name, value in seconds.items())
    print(f"hift: backend auto: {best} (fastest search step here: {times}; --backend NAME chooses another)",
          file=stream, flush=True)
    return best, backends[best]
