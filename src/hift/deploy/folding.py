"""Layer rewrites of the fused path that keep the values: BatchNorm folded into the convolution
before it, max-pooling as strided maxima, linear layers fed contiguous inputs.

Each function here computes what the layer it replaces computes (up to float rounding for the
folding, exactly for the pooling); :func:`hift.deploy.fuse.inference_copy` applies them.
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import nn
from torch.nn import functional as F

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
    against the original (:func:`hift.deploy.fuse.inference_copy` does)."""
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


def poolable(pool: nn.Module) -> bool:
    """``pool`` is a plain square ``nn.MaxPool2d`` (no padding, dilation, ceil mode or indices)."""
    if type(pool) is not nn.MaxPool2d or pool.ceil_mode or pool.return_indices:
        return False
    pairs = [pool.kernel_size, pool.stride, pool.padding, pool.dilation]
    square = all(isinstance(v, int) or v[0] == v[1] for v in pairs)
    return square and _single(pool.padding) == 0 and _single(pool.dilation) == 1


class ContiguousLinear(nn.Linear):
    """``nn.Linear`` that hands its input to the matrix product contiguous: a (cells, 1, C) view
    of a channels-first map (the encoder's feed-forward input) is otherwise multiplied as a batched
    product with the weight copied per cell, several times slower than one matrix product."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x.contiguous(), self.weight, self.bias)

