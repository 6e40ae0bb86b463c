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

Threads beside other programs: :mod:`hift.deploy.cpu_load`.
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
def installed_candidates() -> List[str]:
    """The candidates whose packages are installed here, in :data:`CANDIDATES` order."""
    names = ["fused"]
    # a package that is installed but broken (a missing shared library) raises anything on import:
    # it is no candidate here, as `hift doctor` reports
    try:
        import onnx  # noqa: F401  (the export needs it for both engines)
    except Exception:
        return names
    try:
        import onnxruntime  # noqa: F401
        names.append("onnxruntime")
    except Exception:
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
