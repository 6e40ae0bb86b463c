"""Convolution by tiled FFT (overlap-save) for one image at a time (an algorithm the fused path may
choose per layer; :mod:`hift.deploy.fuse` measures it against the direct kernels).

The image is cut into T x T tiles that overlap by k - 1 (k: the kernel side); each tile's 2-D
real DFT times the conjugate DFT of the zero-padded kernel is the DFT of its circular
cross-correlation, whose first T - k + 1 rows and columns are the tile's valid outputs (no
wrap-around reaches them). Per frequency the sum over input channels is one matrix product
(tiles x C) @ (C x K), complex, run as a real one on interleaved real/imaginary parts, so a
k x k convolution costs about 4 T (T/2 + 1) / (T - k + 1)^2 real multiplications per output and
channel pair instead of k^2 (T = 16, k = 5: 4.0 against 25), with tile and inverse transforms on
top.

The forward transform is ``torch.fft.rfft2``; the inverse is two small matrix products (the rows,
then the half-spectrum columns restricted to the valid outputs), because batched small inverse
FFTs ran several times slower on a CPU than the rest of the convolution together. The bias goes
into the DC frequency. FFT rounding spreads evenly over a tile instead of growing with an output's
number of terms: on HiFT's 5x5 layer the float32 error is the NCHW direct kernel's or lower.
The kernel's transform is held in float32 (the (T (T/2 + 1), 2C, 2K) real form: 57 MB for HiFT's
96 -> 256 5x5 layer at T = 16), computed once in float64.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Optional, Tuple

import torch
from torch.nn import functional as F

# The tile sides offered; the tuner measures each (16 was fastest for HiFT's 5x5 layer, 12 close).
TILES = (12, 16)


def valid_outputs(tile: int, kernel: int) -> int:
    """Outputs per tile side: those no circular wrap-around reaches."""
    return tile - kernel + 1


@lru_cache(maxsize=None)
def inverse_matrices(tile: int, kernel: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """(rows (O, T), columns (O, T/2 + 1)), complex128: the inverse 2-D DFT of a half spectrum,
    restricted to the O = T - k + 1 valid outputs, as ``Re(columns @ (rows @ spectrum))``, with
    the 1 / T^2 scale and the doubled weight of the columns whose conjugates the half omits."""
    outputs, half = valid_outputs(tile, kernel), tile // 2 + 1
    index = torch.arange(outputs, dtype=torch.float64)
    rows = torch.exp(2j * math.pi * torch.outer(index, torch.arange(tile, dtype=torch.float64)) / tile)
    weight = torch.full((half,), 2.0, dtype=torch.float64)
    weight[0] = 1.0
    if tile % 2 == 0:
        weight[-1] = 1.0  # the Nyquist column is its own conjugate
    columns = weight * torch.exp(2j * math.pi * torch.outer(index, torch.arange(half, dtype=torch.float64)) / tile)
    return rows, columns / tile ** 2


def kernel_transform(weight: torch.Tensor, tile: int) -> torch.Tensor:
    """The (T (T/2 + 1), 2C, 2K) float32 matrices that take a tile's interleaved (real, imaginary)
    spectrum over C input channels to that of the K outputs' correlation; from float64."""
    out_channels, in_channels, kernel, _ = weight.shape
    spectrum = torch.fft.rfft2(F.pad(weight.detach().double(), (0, tile - kernel, 0, tile - kernel))).conj()
    spectrum = spectrum.permute(2, 3, 1, 0).reshape(-1, in_channels, out_channels)  # (bins, C, K)
    real, imaginary = spectrum.real, spectrum.imag
    # (x_r + i x_i)(w_r + i w_i): real part x_r w_r - x_i w_i, imaginary part x_r w_i + x_i w_r
    block = torch.empty(spectrum.shape[0], in_channels, 2, out_channels, 2, dtype=torch.float64)
    block[:, :, 0, :, 0], block[:, :, 1, :, 0] = real, -imaginary
    block[:, :, 0, :, 1], block[:, :, 1, :, 1] = imaginary, real
    return block.view(spectrum.shape[0], 2 * in_channels, 2 * out_channels).to(weight.device, weight.dtype)


def fft_conv2d(x: torch.Tensor, transformed: torch.Tensor, bias: Optional[torch.Tensor], kernel: int,
               padding: int, tile: int) -> torch.Tensor:
    """``F.conv2d(x, weight, bias, padding=padding)`` (stride 1, one image) by tiled FFT;
    ``transformed`` is :func:`kernel_transform` of ``weight`` for ``tile``. Returns channels_last."""
    if x.shape[0] != 1:
        raise ValueError(f"the FFT convolution takes one image, got a batch of {x.shape[0]}")
    outputs, half = valid_outputs(tile, kernel), tile // 2 + 1
    channels = x.shape[1]
    out_channels = transformed.shape[-1] // 2
    height, width = x.shape[2] + 2 * padding, x.shape[3] + 2 * padding
    out_height, out_width = height - kernel + 1, width - kernel + 1
    tiles_h, tiles_w = -(-out_height // outputs), -(-out_width // outputs)
    padded = F.pad(x, (padding, padding + tiles_w * outputs + kernel - 1 - width,
                       padding, padding + tiles_h * outputs + kernel - 1 - height))
    image = padded[0].permute(1, 2, 0).contiguous()  # (H, W, C)
    row, col, chan = image.stride()
    tiles = image.as_strided((tile, tile, tiles_h, tiles_w, channels),
                             (row, col, outputs * row, outputs * col, chan))
    spectrum = torch.fft.rfft2(tiles, dim=(0, 1)).reshape(tile * half, tiles_h * tiles_w, channels)
    spectrum = torch.view_as_real(spectrum.contiguous()).view(tile * half, tiles_h * tiles_w, 2 * channels)
    product = torch.view_as_complex(torch.bmm(spectrum, transformed).view(tile * half, tiles_h * tiles_w, out_channels, 2))
    if bias is not None:
        product[0] += tile * tile * bias  # the DC frequency: adds the bias to every output
    rows, columns = (_on(matrix, product) for matrix in inverse_matrices(tile, kernel))
    by_rows = torch.matmul(rows, product.view(tile, -1)).view(outputs, half, -1)
    result = torch.matmul(columns, by_rows).real.view(outputs, outputs, tiles_h, tiles_w, out_channels)
    result = result.permute(2, 0, 3, 1, 4)  # (tile row, row in tile, tile column, column in tile, K)
    out = torch.empty((1, out_channels, out_height, out_width), dtype=x.dtype, device=x.device,
                      memory_format=torch.channels_last)
    _untile(result, out[0].permute(1, 2, 0))
    return out


@lru_cache(maxsize=64)
def _cast(matrix: torch.Tensor, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return matrix.to(device, dtype)


def _on(matrix: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return _cast(matrix, like.dtype, like.device)


def _untile(tiles: torch.Tensor, out: torch.Tensor) -> None:
    """Copy (tile rows, O, tile columns, O, K) into the (H, W, K) view ``out``, whose last row
    and column of tiles may be cut short."""
    outputs = tiles.shape[1]
    height, width = out.shape[:2]
    full_h, full_w = height // outputs, width // outputs
    row_parts = [(0, full_h, outputs)] + ([(full_h, full_h + 1, height - full_h * outputs)] if height % outputs else [])
    col_parts = [(0, full_w, outputs)] + ([(full_w, full_w + 1, width - full_w * outputs)] if width % outputs else [])
    for tile_row, end_row, rows in row_parts:
        for tile_col, end_col, cols in col_parts:
            count_h, count_w = end_row - tile_row, end_col - tile_col
            if count_h == 0 or count_w == 0:
                continue
            target = out[tile_row * outputs:tile_row * outputs + count_h * rows,
                         tile_col * outputs:tile_col * outputs + count_w * cols]
            target.view(count_h, rows, count_w, cols, -1).copy_(tiles[tile_row:end_row, :rows, tile_col:end_col, :cols])
