"""The fast exact HiFT for inference: the ``models/`` network itself, prepared for speed.

:func:`inference_copy` takes any network that ``hift.models`` builds and returns a copy that
computes the same thing (up to float rounding) faster on one sample at a time. Nothing here
says what HiFT computes; everything here is about how fast:

- BatchNorm is folded into the weights of the convolution before it (:func:`fold_batchnorm`,
  checked against the unfolded copy on a probe input);
- 3x3/stride-2 max-pooling layers on NCHW maps run as maxima of strided views (same values;
  ATen's NCHW pooling kernel is several times slower on a CPU; its channels-last one is kept);
- on a CPU the copy holds its weights and activations in channels_last memory, where oneDNN's
  depth-wise and most other kernels are fastest;
- every convolution gets an algorithm as a setting per input size (:class:`TunedConv`):
  ``direct`` (oneDNN on the input as it comes), ``direct_nchw`` and ``direct_channels_last``
  (the same direct kernel in one memory layout), ``nnpack`` (FFT/Winograd, fewer multiplications than a
  direct convolution) and ``nnpack_space_to_depth`` (a stride-2 unpadded convolution as the
  stride-1 one on the space-to-depth image, through NNPACK), both also as ``..._1thread``
  (NNPACK's thread pool can run slower on two threads than on one: 14.8 against 11.3 ms for
  HiFT's 5x5 layer on a 2-core Xeon, same values) and ``winograd_2x2_3x3`` (a 3x3 stride-1
  convolution as Winograd's F(2x2, 3x3): 16 matrix products over 4x4 input tiles, 2.25 times
  fewer multiplications, :mod:`hift.deploy.winograd`) and ``fft_12``/``fft_16`` (a stride-1
  convolution of a 5x5 or larger kernel by tiled FFT on 12x12 or 16x16 tiles, 6 times fewer
  multiplications for a 5x5 kernel, :mod:`hift.deploy.fft`). Which one a layer uses is measured
  on this machine at first use (:func:`tune_convolutions`), kept only when it stays within a
  few times the direct kernel's rounding error; the layers that take most of the time are then
  chosen again in place (:func:`choose_in_place`); the choices are cached per CPU model, torch
  version, thread count and algorithm set in ``$HIFT_CACHE_DIR/conv_algorithms.json`` (default
  ``~/.cache/hift``), as cuDNN's benchmark mode does. Because rounding errors compound through
  the network, the whole search step is then checked against float64 on the crop it was tuned
  on, and choices are undone until it is as accurate as the direct kernels' step, within a
  small factor (:func:`keep_network_accuracy`).

The backend that uses it (``hift.deploy.backends.FusedBackend``) runs the template branch once
per target with the network as it is, and the search branch and head with the copy, the head as a
frozen TorchScript trace of it (:func:`trace_head`).
"""

from __future__ import annotations

import copy
import json
import os
import platform
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import nn
from torch.nn import functional as F

from hift.deploy import fft
from hift.deploy.winograd import SCHEMES, applicable_schemes, kernel_transform, winograd_conv2d

FFT_ALGORITHMS = {f"fft_{tile}": tile for tile in fft.TILES}
CONV_ALGORITHMS = ("direct", "direct_nchw", "direct_channels_last", "nnpack", "nnpack_space_to_depth",
                   "nnpack_1thread", "nnpack_space_to_depth_1thread") + tuple(SCHEMES) + tuple(FFT_ALGORITHMS)
# Kernel sides the FFT convolution is offered for (on 3x3 layers it ran 2-3x slower than Winograd).
FFT_MIN_KERNEL = 5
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


# ---------------------------------------------------------------------------------------------
# BatchNorm folding


def fold_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> Tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of ``bn(conv(x))`` as one convolution (eval statistics).

    w' = w * g / sqrt(var + eps), b' = (b - mean) * g / sqrt(var + eps) + beta; computed in float64
    and rounded once, so the folded layer differs from the pair by float32 rounding only.
    """
    weight = conv.weight.detach().double()
    bias = conv.bias.detach().double() if conv.bias is not None else torch.zeros(weight.shape[0], dtype=torch.float64,
                                                                                 device=weight.device)
    scale = bn.weight.detach().double() / torch.sqrt(bn.running_var.detach().double() + bn.eps)
    folded_weight = weight * scale.reshape(-1, *([1] * (weight.dim() - 1)))
    folded_bias = (bias - bn.running_mean.detach().double()) * scale + bn.bias.detach().double()
    return folded_weight.to(conv.weight.dtype), folded_bias.to(conv.weight.dtype)


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every ``Conv2d`` directly followed by a ``BatchNorm2d`` into the convolution (in place,
    recursively); the BatchNorm becomes ``nn.Identity``.

    "Followed" means adjacent in registration order: in an ``nn.Sequential`` that is the data
    flow; in other modules (EfficientNet's ``_expand_conv``/``_bn0`` ...) it is the usual way of
    writing ``bn(conv(x))`` but not a proof of it, so callers check the folded module's output
    against the original (:func:`inference_copy` does)."""
    for child in module.children():
        fold_batchnorm(child)
    names = list(module._modules)
    for first, second in zip(names, names[1:]):
        conv, bn = module._modules[first], module._modules[second]
        if (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats
                and bn.running_mean is not None and conv.out_channels == bn.num_features):
            weight, bias = fold_conv_bn(conv, bn)
            conv.weight = nn.Parameter(weight, requires_grad=False)
            conv.bias = nn.Parameter(bias, requires_grad=False)
            module._modules[second] = nn.Identity()
    return module


# ---------------------------------------------------------------------------------------------
# Pooling


def strided_max_pool(x: torch.Tensor, kernel: int, stride: int) -> torch.Tensor:
    """``F.max_pool2d(x, kernel, stride)`` (no padding) as maxima of strided views, rows then
    columns: the same values (max is exact), several times less CPU time than ATen's NCHW kernel."""
    out_h = (x.shape[-2] - kernel) // stride + 1
    out_w = (x.shape[-1] - kernel) // stride + 1
    rows = x[..., 0:stride * (out_h - 1) + 1:stride, :]
    for k in range(1, kernel):
        rows = torch.maximum(rows, x[..., k:k + stride * (out_h - 1) + 1:stride, :])
    out = rows[..., 0:stride * (out_w - 1) + 1:stride]
    for k in range(1, kernel):
        out = torch.maximum(out, rows[..., k:k + stride * (out_w - 1) + 1:stride])
    return out


class StridedMaxPool2d(nn.MaxPool2d):
    """``nn.MaxPool2d`` (unpadded, no dilation, floor mode) computed by :func:`strided_max_pool`
    on an NCHW input; a channels_last one goes to ATen's channels-last kernel, which vectorises
    over channels and took half the time of the strided maxima there (96 x 139 x 139: 1.1 against
    2.1 ms, 2 threads)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous():
            return super().forward(x)
        return strided_max_pool(x, _single(self.kernel_size), _single(self.stride))


def _single(value) -> int:
    return value if isinstance(value, int) else value[0]


def _poolable(pool: nn.Module) -> bool:
    if type(pool) is not nn.MaxPool2d or pool.ceil_mode or pool.return_indices:
        return False
    pairs = [pool.kernel_size, pool.stride, pool.padding, pool.dilation]
    square = all(isinstance(v, int) or v[0] == v[1] for v in pairs)
    return square and _single(pool.padding) == 0 and _single(pool.dilation) == 1


# ---------------------------------------------------------------------------------------------
# Convolution algorithms


def nnpack_usable() -> bool:
    """NNPACK is compiled into this torch build and runs on this CPU."""
    try:
        if not torch.backends.nnpack.is_available():
            return False
        x = torch.zeros(1, 4, 8, 8)
        torch._nnpack_spatial_convolution(x, torch.zeros(4, 4, 3, 3), torch.zeros(4), [0, 0], [1, 1])
        return True
    except Exception:  # an unusable NNPACK just means the direct kernels
        return False


class TunedConv:
    """Mixin over ``nn.Conv2d`` (and its subclasses, whose own ``forward`` still runs): the
    convolution itself is done by the algorithm ``algorithms`` names for the input's size, the
    direct kernel for a size it does not name."""

    algorithms: Dict[Tuple[int, int], str]

    def _conv_forward(self, x, weight, bias):
        if _RECORDING is not None:
            _RECORDING.append((self, tuple(x.shape), x.is_contiguous(memory_format=torch.channels_last)))
        algorithm = self.algorithms.get(tuple(x.shape[-2:]), "direct")
        return run_convolution(self, x, algorithm, weight, bias)


# (convolution, input shape, input in channels_last) of every tuned convolution run while
# tune_convolutions records
_RECORDING: Optional[List[Tuple[nn.Module, Tuple[int, ...], bool]]] = None
_TUNED_CLASSES: Dict[type, type] = {}


def _make_tuned(conv: nn.Conv2d) -> None:
    cls = type(conv)
    tuned = _TUNED_CLASSES.get(cls)
    if tuned is None:
        tuned = _TUNED_CLASSES[cls] = type(f"Tuned{cls.__name__}", (TunedConv, cls), {})
    conv.__class__ = tuned
    conv.algorithms = {}


def applicable_algorithms(conv: nn.Conv2d, x_shape: Sequence[int], nnpack: bool) -> List[str]:
    """The algorithms of :data:`CONV_ALGORITHMS` that compute ``conv`` on inputs of ``x_shape``."""
    names = ["direct", "direct_nchw"]
    plain = (conv.padding_mode == "zeros" and not isinstance(conv.padding, str) and conv.dilation == (1, 1)
             and conv.groups == 1 and conv.kernel_size[0] == conv.kernel_size[1])
    if conv.groups == 1 or conv.groups == conv.in_channels:
        names.append("direct_channels_last")
    if plain and x_shape[0] == 1 and conv.stride == (1, 1) and conv.padding[0] == conv.padding[1]:
        names += applicable_schemes(conv.kernel_size)
        names += [name for name, tile in FFT_ALGORITHMS.items()
                  if FFT_MIN_KERNEL <= conv.kernel_size[0] and fft.valid_outputs(tile, conv.kernel_size[0]) >= 4]
    if nnpack and plain and x_shape[0] == 1:
        if conv.stride == (1, 1) and conv.padding[0] == conv.padding[1]:
            names += ["nnpack", "nnpack_1thread"]
        if conv.stride == (2, 2) and conv.padding == (0, 0):
            names += ["nnpack_space_to_depth", "nnpack_space_to_depth_1thread"]
    return names


def _weight_variant(conv: nn.Module, weight: torch.Tensor, algorithm: str) -> torch.Tensor:
    """The weight in the form ``algorithm`` needs, kept with the module (weights are constants here)."""
    cache = conv.__dict__.setdefault("_weight_variants", {})
    key = (algorithm, weight.data_ptr(), weight.device)
    if key not in cache:
        if algorithm == "direct_channels_last":
            cache[key] = weight.contiguous(memory_format=torch.channels_last)
        elif algorithm == "direct_nchw":
            cache[key] = weight.contiguous()
        elif algorithm in SCHEMES:
            cache[key] = kernel_transform(weight, SCHEMES[algorithm])
        elif algorithm in FFT_ALGORITHMS:
            cache[key] = fft.kernel_transform(weight, FFT_ALGORITHMS[algorithm])
        elif algorithm == "nnpack_space_to_depth":
            kernel = weight.shape[-1]
            cache[key] = F.pixel_unshuffle(F.pad(weight.contiguous(), (0, kernel % 2, 0, kernel % 2)), 2).contiguous()
        else:
            cache[key] = weight.contiguous()
    return cache[key]


def drop_unused_weight_variants(conv: nn.Module) -> None:
    """Free the weight forms of the algorithms ``conv`` was measured with but does not use (an
    FFT form of HiFT's 5x5 layer holds 57 MB)."""
    used = {name[:-len("_1thread")] if name.endswith("_1thread") else name for name in conv.algorithms.values()}
    variants = conv.__dict__.get("_weight_variants", {})
    for key in [key for key in variants if key[0] not in used]:
        del variants[key]


def run_convolution(conv: nn.Module, x: torch.Tensor, algorithm: str, weight: torch.Tensor,
                    bias: Optional[torch.Tensor]) -> torch.Tensor:
    """``conv``'s convolution of ``x`` with ``weight``/``bias`` by ``algorithm``."""
    if algorithm.endswith("_1thread"):
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return run_convolution(conv, x, algorithm[:-len("_1thread")], weight, bias)
        finally:
            torch.set_num_threads(threads)
    if algorithm in ("nnpack", "nnpack_space_to_depth") and x.device.type == "cpu" and not torch.is_grad_enabled():
        bias = bias if bias is not None else torch.zeros(weight.shape[0], dtype=weight.dtype)
        if algorithm == "nnpack":
            padding = [conv.padding[0], conv.padding[0]]
            return torch._nnpack_spatial_convolution(x.contiguous(), _weight_variant(conv, weight, algorithm), bias,
                                                     padding, [1, 1])
        # pad to an even size: the padded row/column meets the kernel's zero row/column (an
        # even kernel on an odd image gives one row/column more, cut off)
        image = F.pixel_unshuffle(F.pad(x, (0, x.shape[-1] % 2, 0, x.shape[-2] % 2)), 2).contiguous()
        out = torch._nnpack_spatial_convolution(image, _weight_variant(conv, weight, algorithm), bias, [0, 0], [1, 1])
        kernel = conv.kernel_size[0]
        return out[..., :(x.shape[-2] - kernel) // 2 + 1, :(x.shape[-1] - kernel) // 2 + 1]
    if algorithm in SCHEMES and not torch.is_grad_enabled():
        return winograd_conv2d(x, _weight_variant(conv, weight, algorithm), bias, conv.padding[0], SCHEMES[algorithm])
    if algorithm in FFT_ALGORITHMS and not torch.is_grad_enabled():
        return fft.fft_conv2d(x, _weight_variant(conv, weight, algorithm), bias, conv.kernel_size[0], conv.padding[0],
                              FFT_ALGORITHMS[algorithm])
    if algorithm == "direct_channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
        weight = _weight_variant(conv, weight, algorithm)
    elif algorithm == "direct_nchw":
        x = x.contiguous()
        weight = _weight_variant(conv, weight, algorithm)
    return nn.Conv2d._conv_forward(conv, x, weight, bias)


class ContiguousLinear(nn.Linear):
    """``nn.Linear`` that hands its input to the matrix product contiguous: a (cells, 1, C) view
    of a channels-first map (the encoder's feed-forward input) is otherwise multiplied as a batched
    product with the weight copied per cell, several times slower than one matrix product."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x.contiguous(), self.weight, self.bias)


# ---------------------------------------------------------------------------------------------
# Measuring the algorithms


def cache_dir() -> Path:
    """hift's cache folder: ``$HIFT_CACHE_DIR``, else ``~/.cache/hift``."""
    return Path(os.environ.get("HIFT_CACHE_DIR") or Path.home() / ".cache" / "hift")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else what Python's platform says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_flags() -> set:
    """The CPU's ISA flags (``/proc/cpuinfo`` on Linux; empty where unknown)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def machine_key(device: torch.device) -> str:
    """What a measured choice depends on besides the layer: CPU model, torch, thread count, and
    the algorithms there were to choose from (a choice among fewer is measured again)."""
    return (f"{cpu_model()} | torch {torch.__version__} | {torch.get_num_threads()} threads | {device.type}"
            f" | {' '.join(CONV_ALGORITHMS)}")


def layer_signature(conv: nn.Conv2d, x_shape: Sequence[int]) -> str:
    return (f"{type(conv).__mro__[2].__name__} {conv.in_channels}->{conv.out_channels} k{tuple(conv.kernel_size)} "
            f"s{tuple(conv.stride)} p{conv.padding} g{conv.groups} in{tuple(x_shape)}")


def _read_cache(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):  # no cache yet, or a damaged one: measure again
        return {}


def _write_cache(path: Path, data: dict) -> None:
    from hift.io.atomic import write_text_atomic

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
    except OSError:  # a read-only cache only costs the measurement next time
        pass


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


def tune_convolutions(model: nn.Module, search_image: torch.Tensor, template_features: Sequence[torch.Tensor],
                      use_cache: bool = True) -> List[dict]:
    """Give every tuned convolution of ``model`` that its search step (``head_forward(extract(
    search_image), template_features)``) reaches its measured algorithm for the input size it sees
    there (cached per machine, see the module docstring), then check the whole step's accuracy on
    this input (:func:`keep_network_accuracy`).

    Returns one entry per (layer, input size): name, signature, algorithm and, when measured now,
    the measurements; an entry whose choice the accuracy check undid names it in ``reverted_from``."""
    global _RECORDING
    device = next(model.parameters()).device

    def run_search_step():
        return model.head_forward(model.extract(search_image), template_features)

    names = {module: name for name, module in model.named_modules()}
    _RECORDING = []
    try:
        with torch.inference_mode():
            run_search_step()
        # the convolution's own input (after a subclass's padding), once per layer and size
        seen = {(names[conv], shape): (conv, channels_last) for conv, shape, channels_last in _RECORDING}
    finally:
        _RECORDING = None
    nnpack = device.type == "cpu" and nnpack_usable()
    path = cache_dir() / "conv_algorithms.json"
    cache = _read_cache(path) if use_cache else {}
    key = machine_key(device)
    known = cache.setdefault(key, {})
    report, changed = [], False
    fresh: List[Tuple[nn.Module, Tuple[int, int], dict]] = []  # measured now: chosen again in place
    layers: List[Tuple[nn.Module, Tuple[int, int], dict]] = []
    for (name, shape), (conv, channels_last) in seen.items():
        signature = layer_signature(conv, shape) + (" cl" if channels_last else "")
        candidates = applicable_algorithms(conv, shape, nnpack) if device.type == "cpu" else ["direct"]
        entry = {"layer": name, "signature": signature}
        algorithm = known.get(signature)
        if algorithm not in candidates:
            if len(candidates) == 1:
                algorithm = "direct"
            else:
                entry["measured"] = measure_algorithms(conv, shape, candidates, channels_last)
                algorithm = choose_algorithm(entry["measured"])
                known[signature] = algorithm
                changed = True
        conv.algorithms[tuple(shape[-2:])] = algorithm
        entry["algorithm"] = algorithm
        report.append(entry)
        layers.append((conv, tuple(shape[-2:]), entry))
        if "measured" in entry:
            fresh.append(layers[-1])
    if fresh:
        choose_in_place(fresh, run_search_step)
        for conv, size, entry in fresh:
            known[entry["signature"]] = entry["algorithm"]
    if device.type == "cpu":
        # not cached: the check is about this network on this input, the cache about layers
        keep_network_accuracy(model, layers, search_image, template_features)
    for conv, _, _ in layers:
        drop_unused_weight_variants(conv)
    if changed and use_cache:
        _write_cache(path, cache)
    return report


# The tuned search step's largest relative deviation from float64 may be this many times that of
# the same step with every convolution by the NCHW direct kernel (eager PyTorch's) ...
NETWORK_ERROR_RATIO = 3.0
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


def keep_network_accuracy(model: nn.Module, layers: List[Tuple[nn.Module, Tuple[int, int], dict]],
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


def choose_in_place(layers: List[Tuple[nn.Module, Tuple[int, int], dict]], run_search_step) -> None:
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


# ---------------------------------------------------------------------------------------------
# The head as a frozen TorchScript trace

# A traced head is used only when its outputs stay this close to the module's (relative, as
# output_error): the trace runs the same operations, so anything more is a tracing fault.
TRACE_TOLERANCE = 1e-6


class _Head(nn.Module):
    def __init__(self, model: nn.Module, levels: int):
        super().__init__()
        self.model, self.levels = model, levels

    def forward(self, *features: torch.Tensor) -> Tuple[torch.Tensor, ...]:
        outputs = self.model.head_forward(list(features[:self.levels]), list(features[self.levels:]))
        return tuple(outputs[name] for name in ("cls1", "cls2", "loc"))


def trace_head(model: nn.Module, search_features: Sequence[torch.Tensor],
               template_features: Sequence[torch.Tensor]):
    """``model.head_forward`` as a frozen TorchScript trace for features of these shapes, called
    as ``traced(*search_features, *template_features)`` -> (cls1, cls2, loc); None where it cannot
    stand in for the module: a head convolution on a one-thread algorithm (a trace does not record
    the thread switch), a failing trace, or outputs beyond :data:`TRACE_TOLERANCE`.

    Why: the head is many small operations (correlation, transformer, towers) whose Python
    overhead the trace removes; on the published network 16.5 -> 13.9 ms a frame (2 threads)."""
    import warnings

    head_modules = (module for name, child in model.named_children() if name != "backbone" for module in child.modules())
    for module in head_modules:  # the backbone runs outside the trace
        if isinstance(module, TunedConv) and any(name.endswith("_1thread") for name in module.algorithms.values()):
            return None
    inputs = tuple(search_features) + tuple(template_features)
    head = _Head(model, len(search_features)).eval()
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # tracer notes on shapes fixed per search size
            traced = torch.jit.freeze(torch.jit.trace(head, inputs, check_trace=False))
            got = traced(*inputs)
            want = head(*inputs)
    except Exception:  # an untraceable head just runs as a module
        return None
    return traced if output_error(got, want) <= TRACE_TOLERANCE else None


# ---------------------------------------------------------------------------------------------
# The inference copy


def inference_copy(model: nn.Module, device: torch.device | str = "cpu", probe_size: int = 127) -> nn.Module:
    """A copy of ``model`` in eval mode on ``device`` with BatchNorm folded, fast pooling, and tuned
    convolutions (each ``direct`` until :func:`tune_convolutions` measures it).

    The folding is checked on a probe image of ``probe_size``: a backbone whose BatchNorm does not
    directly follow its neighbour convolution keeps the unfolded layers (same speed as eager there)."""
    device = torch.device(device)
    model = model.eval()
    fast = copy.deepcopy(model).to(device).eval()
    for parameter in fast.parameters():
        parameter.requires_grad_(False)
    folded = fold_batchnorm(copy.deepcopy(fast.backbone)).eval()
    probe = (torch.rand(1, 3, probe_size, probe_size, generator=torch.Generator().manual_seed(0)) * 255).to(device)
    with torch.inference_mode():
        expected, got = fast.backbone(probe), folded(probe)
    if all(torch.allclose(a, b, rtol=1e-4, atol=1e-4 * float(a.abs().max())) for a, b in zip(expected, got)):
        fast.backbone = folded
    for name, module in list(fast.named_children()):
        if name != "backbone":
            fold_batchnorm(module)  # the network's own Sequential blocks (conv, BN, ReLU)
    for module in fast.modules():
        if isinstance(module, nn.Conv2d):
            _make_tuned(module)
        elif _poolable(module):
            module.__class__ = StridedMaxPool2d
        elif type(module) is nn.Linear:
            module.__class__ = ContiguousLinear
    if device.type == "cpu":
        fast = fast.to(memory_format=torch.channels_last)
    return fast
