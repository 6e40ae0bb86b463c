"""Winograd convolution F(m x m, r x r) for one image at a time (an algorithm the fused path may
choose per layer; :mod:`hift.deploy.fuse` measures it against the direct kernels).

Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks" (CVPR 2016): an m x m output
tile is Y = A^T [(G g G^T) * (B^T d B)] A, for an n x n input tile d (n = m + r - 1) and an r x r
kernel g, so the convolution becomes n^2 matrix products (tiles x C) @ (C x K) with
r^2 m^2 / n^2 times fewer multiplications than the direct one (F(2x2, 3x3): 2.25).

The matrices follow from n - 1 interpolation points plus the point at infinity (Toom-Cook):
A^T[i, j] = a_j^i and G[j, k] = a_j^k for the finite points; B^T is the unique solution of the
1-D identity sum_j A^T[i, j] G[j, k] B^T[j, l] = [l == i + k] (correlation, as ``F.conv2d``),
solved in float64, snapped to rationals and checked exactly (:func:`winograd_matrices`). Each row
of B^T is scaled to entries of at most 1 (the scale moves into G, applied to the weights once in
float64), so the run-time transforms round little: on HiFT's 3x3 layers the float32 error is
about 3 times the NCHW direct kernel's and below the channels-last direct kernel's.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch.nn import functional as F


@dataclass(frozen=True)
class WinogradScheme:
    """F(``output`` x ``output``, ``kernel`` x ``kernel``) with its interpolation points."""

    output: int
    kernel: int
    points: Tuple[Fraction, ...]

    @property
    def tile(self) -> int:
        return self.output + self.kernel - 1


# F(4x4, 3x3) and every F(m x m, 5x5) tried (points 0, +-1, +-2, +-1/2) round 10-20 times worse
# than the direct kernel in float32 on HiFT's layers, so only F(2x2, 3x3) is offered.
SCHEMES: Dict[str, WinogradScheme] = {
    "winograd_2x2_3x3": WinogradScheme(2, 3, (Fraction(0), Fraction(1), Fraction(-1))),
}


@lru_cache(maxsize=None)
def winograd_matrices(scheme: WinogradScheme) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A^T (m, n), G (n, r), B^T (n, n)) as float64 arrays, exact rationals checked exactly."""
    m, r, n = scheme.output, scheme.kernel, scheme.tile
    if len(scheme.points) != n - 1:
        raise ValueError(f"F({m}, {r}) needs {n - 1} finite points, got {len(scheme.points)}")
    a_t = [[Fraction(0)] * n for _ in range(m)]
    g = [[Fraction(0)] * r for _ in range(n)]
    for j, point in enumerate(scheme.points):
        for i in range(m):
            a_t[i][j] = point ** i
        for k in range(r):
            g[j][k] = point ** k
    a_t[m - 1][n - 1] = g[n - 1][r - 1] = Fraction(1)
    # the identity is linear in B^T: one equation per (i, k, l)
    rows, rhs = [], []
    for i in range(m):
        for k in range(r):
            for l in range(n):
                row = np.zeros((n, n))
                row[:, l] = [float(a_t[i][j] * g[j][k]) for j in range(n)]
                rows.append(row.ravel())
                rhs.append(1.0 if l == i + k else 0.0)
    solution = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0].reshape(n, n)
    b_t = [[Fraction(float(v)).limit_denominator(10 ** 4) for v in row] for row in solution]
    for j in range(n):  # row scale into G
        scale = max(abs(v) for v in b_t[j])
        b_t[j] = [v / scale for v in b_t[j]]
        g[j] = [v * scale for v in g[j]]
    for i in range(m):
        for k in range(r):
            for l in range(n):
                value = sum(a_t[i][j] * g[j][k] * b_t[j][l] for j in range(n))
                if value != (1 if l == i + k else 0):
                    raise ArithmeticError(f"F({m}, {r}) with points {scheme.points}: the transforms are not exact")
    as_array = lambda matrix: np.array([[float(v) for v in row] for row in matrix])  # noqa: E731
    return as_array(a_t), as_array(g), as_array(b_t)


def bias_frequency(scheme: WinogradScheme) -> int:
    """Flat index of the frequency (point 1, point 1): A^T's column of point 1 is all ones, so a
    bias added there reaches each output of a tile exactly once."""
    j = list(scheme.points).index(Fraction(1))
    return j * scheme.tile + j


def kernel_transform(weight: torch.Tensor, scheme: WinogradScheme) -> torch.Tensor:
    """(K, C, r, r) kernel -> G g G^T of every frequency as (n^2, C, K), computed in float64."""
    g = torch.from_numpy(winograd_matrices(scheme)[1]).to(weight.device)
    transformed = torch.einsum("ia,kcab,jb->ijkc", g, weight.detach().double(), g)
    n = scheme.tile
    return transformed.reshape(n * n, weight.shape[0], weight.shape[1]).transpose(1, 2).contiguous().to(weight.dtype)


_TRANSFORMS: Dict[Tuple[WinogradScheme, torch.device, torch.dtype], Tuple[torch.Tensor, torch.Tensor]] = {}


def _transforms(scheme: WinogradScheme, device: torch.device, dtype: torch.dtype) -> Tuple[torch.Tensor, torch.Tensor]:
    key = (scheme, device, dtype)
    if key not in _TRANSFORMS:
        a_t, _, b_t = winograd_matrices(scheme)
        _TRANSFORMS[key] = (torch.from_numpy(np.kron(b_t, b_t)).to(device=device, dtype=dtype),
                            torch.from_numpy(np.kron(a_t, a_t)).to(device=device, dtype=dtype))
    return _TRANSFORMS[key]


def winograd_conv2d(x: torch.Tensor, kernel: torch.Tensor, bias: Optional[torch.Tensor], padding: int,
                    scheme: WinogradScheme) -> torch.Tensor:
    """Stride-1 convolution of one image ``x`` (1, C, H, W) with ``kernel`` from
    :func:`kernel_transform`, zero ``padding`` on every side; output (1, K, H', W') in
    channels_last memory.

    Works on the channels-last view: each tile element is a strided slice whose rows are runs of C
    channels, so the input transform, the n^2 (tiles x C) @ (C x K) products and the output
    transform are plain matrix products."""
    m, r, n = scheme.output, scheme.kernel, scheme.tile
    image = x[0].permute(1, 2, 0)  # (H, W, C), a view of channels_last memory
    out_h, out_w = image.shape[0] + 2 * padding - r + 1, image.shape[1] + 2 * padding - r + 1
    tiles_h, tiles_w = -(-out_h // m), -(-out_w // m)
    pad_h = m * tiles_h + r - 1 - image.shape[0] - padding
    pad_w = m * tiles_w + r - 1 - image.shape[1] - padding
    if padding or pad_h or pad_w:
        image = F.pad(image, (0, 0, padding, pad_w, padding, pad_h))
    channels, outputs = kernel.shape[1], kernel.shape[2]
    input_transform, output_transform = _transforms(scheme, x.device, x.dtype)
    tiles = torch.stack([image[a:a + m * tiles_h:m, b:b + m * tiles_w:m] for a in range(n) for b in range(n)])
    transformed = torch.mm(input_transform, tiles.reshape(n * n, -1)).reshape(n * n, tiles_h * tiles_w, channels)
    products = torch.bmm(transformed, kernel)
    if bias is not None:
        products[bias_frequency(scheme)].add_(bias)
    out = torch.mm(output_transform, products.reshape(n * n, -1)).reshape(m, m, tiles_h, tiles_w, outputs)
    out = out.permute(2, 0, 3, 1, 4).reshape(m * tiles_h, m * tiles_w, outputs)
    if out.shape[0] != out_h or out.shape[1] != out_w:
        out = out[:out_h, :out_w].contiguous()
    # the strides of a channels_last tensor, the batch's included (oneDNN reads a batch stride of
    # C, as permute()[None] gives, as NCHW and converts)
    return out.as_strided((1, outputs, out_h, out_w), (out_h * out_w * outputs, 1, out_w * outputs, outputs))


def applicable_schemes(kernel_size: Sequence[int]) -> Tuple[str, ...]:
    """Names of the schemes for a square kernel of this size."""
    return tuple(name for name, scheme in SCHEMES.items() if tuple(kernel_size) == (scheme.kernel, scheme.kernel))
