"""The convolution algorithms of the fused path and the layer class that runs them.

Every convolution of the inference copy becomes a :class:`TunedConv`: its ``algorithms`` map an
input size to one of :data:`CONV_ALGORITHMS`, each computing the same convolution (up to float
rounding) another way: ``direct`` (oneDNN on the input as it comes), ``direct_nchw`` and
``direct_channels_last`` (the same kernel in one memory layout), ``nnpack`` and
``nnpack_space_to_depth`` (NNPACK, the latter for stride-2 unpadded layers on the space-to-depth
image), their ``..._1thread`` forms, Winograd F(2x2, 3x3) (:mod:`hift.deploy.winograd`) and
tiled FFT (:mod:`hift.deploy.fft`). Which one a layer uses is chosen by :mod:`hift.deploy.tuning`.
"""

from __future__ import annotations

import contextlib
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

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


# (convolution, input shape, input in channels_last) of every tuned convolution run inside
# recorded_convolutions()
_RECORDING: Optional[List[Tuple[nn.Module, Tuple[int, ...], bool]]] = None
_TUNED_CLASSES: Dict[type, type] = {}


@contextlib.contextmanager
def recorded_convolutions() -> Iterator[List[Tuple[nn.Module, Tuple[int, ...], bool]]]:
    """Within the block, every tuned convolution that runs appends (module, input shape, input in
    channels_last) to the list this yields (its own input, after a subclass's padding)."""
    global _RECORDING
    _RECORDING = []
    try:
        yield _RECORDING
    finally:
        _RECORDING = None


def make_tuned(conv: nn.Conv2d) -> None:
    """Turn ``conv`` into a :class:`TunedConv` of its own class (in place), every size ``direct``."""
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

