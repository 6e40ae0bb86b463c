"""Choosing each convolution's algorithm on this machine, and checking the whole step's accuracy.

:func:`tune_convolutions` gives every :class:`~hift.deploy.conv_algorithms.TunedConv` of a
network the algorithm measured fastest on this machine for the input size it sees in the search
step (:func:`measure_algorithms`, kept only when it stays within a few times the direct
kernel's rounding error, :func:`choose_algorithm`); the layers that take most of the time are
then chosen again in place (:func:`choose_in_place`). Because rounding errors compound through
the network, the whole search step is then checked against float64 and choices are undone until
it is as accurate as the direct kernels' step (:func:`keep_network_accuracy`).
Both the choices and the check's outcome are cached (:mod:`hift.deploy.tuning_cache`), as cuDNN's
benchmark mode does, so a later run on the same machine measures nothing.
"""

from __future__ import annotations

import copy
import time
from typing import Dict, List, Sequence, Tuple

import torch
from torch import nn
from torch.nn import functional as F

from hift.deploy.conv_algorithms import (TunedConv, applicable_algorithms, drop_unused_weight_variants,
                                         nnpack_usable, recorded_convolutions, run_convolution)
from hift.deploy.tuning_cache import (StartupNotice, cache_dir, cached_entry, layer_signature, machine_key,
                                      network_check_key, read_cache, update_cache)

# (convolution, input size, report entry) of each tuned layer of a search step
Layer = Tuple[nn.Module, Tuple[int, int], dict]
ALGORITHMS_FILE = "conv_algorithms.json"
NETWORK_CHECKS_FILE = "network_checks.json"

# A measured algorithm is used when its error against float64 stays within this many times the
# direct kernel's error (FFT and Winograd round differently; a few times is float noise).
MAX_ERROR_RATIO = 8.0
# ... and when it is at least this much faster than the direct kernel (timing noise otherwise).
MIN_SPEED_GAIN = 0.05
# Side of the image on which an algorithm's rounding error is measured.
ERROR_PROBE_SIDE = 24
# A layer that takes at least this share of the measured layers' time is chosen again in place:
# the whole search step timed with each of its candidates (those within IN_PLACE_SLOWER of the
# fastest alone), so that the layout changes and thread hand-overs around it count too (alone, a
# one-thread NNPACK layer measured 5.3 ms against 6.9 for oneDNN's; in place, the step was 4 ms
# faster with oneDNN's, whose channels-last output the next pooling reads faster).
IN_PLACE_SHARE = 0.05
IN_PLACE_SLOWER = 2.0
IN_PLACE_REPEATS = 5
# In place, another candidate replaces the one chosen alone only when the step is at least this
# share faster with it (Winograd on layer 3, 1.5x the direct kernel's speed alone, once lost to it
# in place by 1.6%: noise). The step's least time over the repeats is compared, as alone: on a busy
# machine a step's median over 25 interleaved repeats lay 25-40% above its least time.
IN_PLACE_MARGIN = 0.02


def _fastest_seconds(function, repeats: int = 5) -> float:
    """Least wall time of ``repeats`` calls: other work on the machine only ever adds time."""
    function()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def measure_algorithms(conv: nn.Module, x_shape: Sequence[int], candidates: Sequence[str],
                       channels_last: bool = False) -> Dict[str, dict]:
    """{algorithm: {"seconds", "error_ratio"}} for ``conv`` on a random input of ``x_shape`` (in
    channels_last memory when ``channels_last``, as the network passes it); the error ratio is the
    algorithm's largest deviation from a float64 convolution over that of the NCHW direct kernel
    (eager PyTorch's)."""
    generator = torch.Generator().manual_seed(0)
    x = torch.rand(tuple(x_shape), generator=generator).to(conv.weight.device)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    weight, bias = conv.weight.detach(), conv.bias.detach() if conv.bias is not None else None
    # the rounding is the same on a smaller image (same channels, kernel, tiles): float64 is slow
    side = max(ERROR_PROBE_SIDE, conv.kernel_size[0] + 2 * conv.stride[0])
    probe = x[..., :side, :side]
    exact = F.conv2d(probe.double(), weight.double(), bias.double() if bias is not None else None, conv.stride,
                     conv.padding, conv.dilation, conv.groups)
    results = {}
    with torch.inference_mode():
        for algorithm in candidates:
            out = run_convolution(conv, probe, algorithm, weight, bias)
            error = float((out.double() - exact).abs().max())
            seconds = _fastest_seconds(lambda: run_convolution(conv, x, algorithm, weight, bias))
            results[algorithm] = {"seconds": seconds, "error": error}
    floor = max(results["direct_nchw" if "direct_nchw" in results else "direct"]["error"], 1e-12)
    for entry in results.values():
        entry["error_ratio"] = entry.pop("error") / floor
    return results


def choose_algorithm(measured: Dict[str, dict]) -> str:
    """The fastest algorithm within :data:`MAX_ERROR_RATIO`, if :data:`MIN_SPEED_GAIN` faster than direct."""
    direct = measured["direct"]["seconds"]
    accurate = {name: entry["seconds"] for name, entry in measured.items() if entry["error_ratio"] <= MAX_ERROR_RATIO}
    best = min(accurate, key=accurate.get)
    return best if accurate[best] < (1 - MIN_SPEED_GAIN) * direct else "direct"


def _convolutions_in_step(model: nn.Module, run_search_step) -> Dict[Tuple[str, tuple], Tuple[nn.Module, bool]]:
    """{(layer name, input shape): (convolution, input in channels_last)} of the tuned
    convolutions one search step runs, in the order they run (their own inputs, after a
    subclass's padding)."""
    names = {module: name for name, module in model.named_modules()}
    with recorded_convolutions() as recording, torch.inference_mode():
        run_search_step()
    return {(names[conv], shape): (conv, channels_last) for conv, shape, channels_last in recording}


def _choose_for_layer(conv: nn.Module, name: str, shape: tuple, channels_last: bool, known: Dict[str, str],
                      nnpack: bool, device: torch.device, notice) -> Layer:
    """Set ``conv``'s algorithm for ``shape``: the cached one (``known``, by layer signature) when
    it is still a candidate, else measured now (the entry then holds the measurements and ``known``
    the choice)."""
    signature = layer_signature(conv, shape) + (" cl" if channels_last else "")
    candidates = applicable_algorithms(conv, shape, nnpack) if device.type == "cpu" else ["direct"]
    entry = {"layer": name, "signature": signature}
    algorithm = known.get(signature)
    if algorithm not in candidates:
        if len(candidates) == 1:
            algorithm = "direct"
        else:
            notice("measuring the convolution algorithms")
            entry["measured"] = measure_algorithms(conv, shape, candidates, channels_last)
            algorithm = known[signature] = choose_algorithm(entry["measured"])
    conv.algorithms[tuple(shape[-2:])] = entry["algorithm"] = algorithm
    return conv, tuple(shape[-2:]), entry


def tune_convolutions(model: nn.Module, search_image: torch.Tensor, template_features: Sequence[torch.Tensor],
                      use_cache: bool = True, notice=None) -> List[dict]:
    """Give every tuned convolution of ``model`` that its search step (``head_forward(extract(
    search_image), template_features)``) reaches its measured algorithm for the input size it sees
    there (cached per machine, see the module docstring), then check the whole step's accuracy
    (:func:`checked_network_accuracy`). ``notice(what)`` is called before anything is measured
    (default: a :class:`~hift.deploy.tuning_cache.StartupNotice`, one line on stderr).

    Returns one entry per (layer, input size): name, signature, algorithm and, when measured now,
    the measurements; an entry whose choice the accuracy check undid names it in ``reverted_from``."""
    device = next(model.parameters()).device
    notice = notice or StartupNotice()

    def run_search_step():
        return model.head_forward(model.extract(search_image), template_features)

    seen = _convolutions_in_step(model, run_search_step)
    path = cache_dir() / ALGORITHMS_FILE
    key = machine_key(device)
    known = dict(read_cache(path).get(key, {})) if use_cache else {}
    nnpack = device.type == "cpu" and nnpack_usable()
    layers = [_choose_for_layer(conv, name, shape, channels_last, known, nnpack, device, notice)
              for (name, shape), (conv, channels_last) in seen.items()]
    fresh = [layer for layer in layers if "measured" in layer[2]]  # measured now: chosen again in place
    if fresh:
        choose_in_place(fresh, run_search_step)
        for _, _, entry in fresh:
            known[entry["signature"]] = entry["algorithm"]
        if use_cache:
            update_cache(path, key, known)
    if device.type == "cpu":
        checked_network_accuracy(model, layers, search_image, template_features, use_cache, notice)
    for conv, _, _ in layers:
        drop_unused_weight_variants(conv)
    return [entry for _, _, entry in layers]


def _layer_choices(layers: Sequence[Layer]) -> Dict[str, str]:
    """{"layer HxW": algorithm} of a step's layers (what a network check checks)."""
    return {f"{entry['layer']} {size[0]}x{size[1]}": conv.algorithms[size] for conv, size, entry in layers}


def _apply_network_check(layers: Sequence[Layer], record: dict) -> bool:
    """Set the algorithms a cached network check ended with; False when the record does not fit
    these layers (then the check runs again)."""
    final, reverted = record.get("algorithms"), record.get("reverted_from", {})
    if not isinstance(final, dict) or set(final) != set(_layer_choices(layers)):
        return False
    for conv, size, entry in layers:
        name = f"{entry['layer']} {size[0]}x{size[1]}"
        if name in reverted:
            entry["reverted_from"] = reverted[name]
        entry["algorithm"] = conv.algorithms[size] = final[name]
    if layers and isinstance(record.get("network_error"), dict):
        layers[0][2]["network_error"] = dict(record["network_error"], cached=True)
    return True


def checked_network_accuracy(model: nn.Module, layers: List[Layer], search_image: torch.Tensor,
                             template_features: Sequence[torch.Tensor], use_cache: bool = True, notice=None) -> None:
    """:func:`keep_network_accuracy`, or its cached outcome: the check depends on the machine
    (its kernels' rounding), the model, the input shapes and the choices checked, all in the key
    (:func:`~hift.deploy.tuning_cache.network_check_key`); its float64 run of the whole network
    is the slowest part of a start-up (18 s of the published network's on a busy 2-core EPYC)."""
    if not layers:
        return
    path = cache_dir() / NETWORK_CHECKS_FILE
    key = network_check_key(search_image.device, model, search_image, template_features,
                            [f"{name} {algorithm}" for name, algorithm in _layer_choices(layers).items()])
    record = cached_entry(path, key) if use_cache else None
    if record is not None and _apply_network_check(layers, record):
        return
    (notice or StartupNotice())("checking the tuned network against float64")
    keep_network_accuracy(model, layers, search_image, template_features)
    if use_cache:
        reverted = {f"{entry['layer']} {size[0]}x{size[1]}": entry["reverted_from"]
                    for _, size, entry in layers if "reverted_from" in entry}
        update_cache(path, key, {"algorithms": _layer_choices(layers), "reverted_from": reverted,
                                 "network_error": layers[0][2].get("network_error")})


# the same step with every convolution by the NCHW direct kernel (eager PyTorch's) ... (no more:
# the published float32 vectors lie up to 6e-5 from float64 on the noise crop, and the reference
# tests allow 1e-4 from them, so a tuned step 3x the direct kernels' 3.6e-5 failed them on an EPYC)
NETWORK_ERROR_RATIO = 1.0
# ... or this much, whichever is more (a step whose direct error is tiny need not be tinier).
NETWORK_ERROR_FLOOR = 1e-5
# Each convolution algorithm's fallback when the step is not accurate enough.
FALLBACK = {"direct": "direct_nchw", "direct_channels_last": "direct_nchw"}


def output_error(outputs, exact) -> float:
    """Largest ``|got - exact| / (1 + |exact|)`` over the tensors of two step outputs (a dict, a
    sequence or one tensor), the form of the reference tests' bound."""
    if isinstance(outputs, dict):
        outputs, exact = list(outputs.values()), [exact[name] for name in outputs]
    elif isinstance(outputs, torch.Tensor):
        outputs, exact = [outputs], [exact]
    return max(float(((got.double() - want.double()).abs() / (1 + want.double().abs())).max())
               for got, want in zip(outputs, exact))


def keep_network_accuracy(model: nn.Module, layers: List[Layer],
                          search_image: torch.Tensor, template_features: Sequence[torch.Tensor]) -> None:
    """Undo algorithm choices until the search step on this input is within
    :data:`NETWORK_ERROR_RATIO` (or :data:`NETWORK_ERROR_FLOOR`) of the NCHW direct kernels'
    deviation from float64.

    Each layer is measured alone (:func:`measure_algorithms`), but errors compound through the
    network: choices that each passed alone once moved the published network's ``cls2`` 2.2e-4
    from the reference on its noise crop, where the reference tests allow 1e-4.
    Greedy: each round makes the one fallback (:data:`FALLBACK`, anything else -> ``direct``)
    that lowers the step's error most, among the layers on a fast algorithm while there are any.
    Sets ``reverted_from`` (and the new ``algorithm``) in the entries it changes and
    ``network_error`` (tuned, direct) in the first."""
    if not layers:
        return
    exact_model = copy.deepcopy(model).double()
    for module in exact_model.modules():
        if isinstance(module, TunedConv):
            module.algorithms = {}  # the direct kernel, in float64
    with torch.inference_mode():
        exact = exact_model.head_forward(exact_model.extract(search_image.double()),
                                         [feature.double() for feature in template_features])
        del exact_model

        def step_error() -> float:
            return output_error(model.head_forward(model.extract(search_image), template_features), exact)

        chosen = [conv.algorithms[size] for conv, size, _ in layers]
        for conv, size, _ in layers:
            conv.algorithms[size] = "direct_nchw"
        direct_error = step_error()
        for (conv, size, _), algorithm in zip(layers, chosen):
            conv.algorithms[size] = algorithm
        budget = max(NETWORK_ERROR_RATIO * direct_error, NETWORK_ERROR_FLOOR)
        error = step_error()
        while error > budget:
            # the fast algorithms (FFT, Winograd, NNPACK) first; the direct kernels' layouts last
            current = [conv.algorithms[size] for conv, size, _ in layers]
            fast_ones = [index for index, name in enumerate(current) if name not in FALLBACK and name != "direct_nchw"]
            direct_ones = [index for index, name in enumerate(current) if name in FALLBACK]
            trials = {}
            for index in fast_ones or direct_ones:
                conv, size, _ = layers[index]
                conv.algorithms[size] = FALLBACK.get(current[index], "direct")
                trials[index] = step_error()
                conv.algorithms[size] = current[index]
            if not trials:
                break
            index = min(trials, key=trials.get)
            conv, size, entry = layers[index]
            entry.setdefault("reverted_from", entry["algorithm"])
            entry["algorithm"] = conv.algorithms[size] = FALLBACK.get(conv.algorithms[size], "direct")
            error = trials[index]
    layers[0][2]["network_error"] = {"tuned": error, "direct_nchw": direct_error}


def choose_in_place(layers: List[Layer], run_search_step) -> None:
    """Choose again, for the layers that take most of the time (:data:`IN_PLACE_SHARE`), by timing
    the whole search step with each accurate candidate, interleaved, least time of
    :data:`IN_PLACE_REPEATS`; biggest layer first, the others as chosen so far. Updates each
    entry's ``algorithm`` and adds ``in_place_ms`` (candidate: step milliseconds)."""
    times = {id(entry): entry["measured"][entry["algorithm"]]["seconds"] for _, _, entry in layers}
    total = sum(times.values())
    for conv, size, entry in sorted(layers, key=lambda layer: -times[id(layer[2])]):
        if times[id(entry)] < IN_PLACE_SHARE * total:
            break
        measured = entry["measured"]
        accurate = {name: m["seconds"] for name, m in measured.items() if m["error_ratio"] <= MAX_ERROR_RATIO}
        fastest = min(accurate.values())
        candidates = [name for name, seconds in accurate.items() if seconds <= IN_PLACE_SLOWER * fastest]
        if len(candidates) < 2:
            continue
        steps: Dict[str, List[float]] = {name: [] for name in candidates}
        with torch.inference_mode():
            for name in candidates:  # warm each (weight variants, NNPACK's buffers)
                conv.algorithms[size] = name
                run_search_step()
            for _ in range(IN_PLACE_REPEATS):
                for name in candidates:
                    conv.algorithms[size] = name
                    start = time.perf_counter()
                    run_search_step()
                    steps[name].append(time.perf_counter() - start)
        least = {name: min(values) for name, values in steps.items()}
        best = min(least, key=least.get)
        alone = entry["algorithm"]
        if alone in least and least[best] > (1 - IN_PLACE_MARGIN) * least[alone]:
            best = alone
        entry["algorithm"] = conv.algorithms[size] = best
        entry["in_place_ms"] = {name: round(1e3 * value, 3) for name, value in least.items()}


