"""The tiled-FFT convolution, an algorithm the fused path may choose for 5x5 and larger kernels:
it computes F.conv2d (float64 to 1e-11, any size, padding and memory layout, with the last tiles
cut short), rounds no worse than the NCHW direct kernel in float32 on HiFT's 5x5 layer, and the
tuner offers it only where it applies."""

import pytest
import torch
from torch import nn
from torch.nn import functional as F

from conftest import float32_rounding
from hift.deploy.fft import fft_conv2d, inverse_matrices, kernel_transform, valid_outputs
from hift.deploy.fuse import applicable_algorithms, run_convolution


@pytest.mark.parametrize("channels, outputs, height, width, kernel, padding, tile", [
    (5, 7, 23, 17, 5, 0, 16), (3, 4, 9, 9, 5, 2, 12), (8, 6, 40, 41, 7, 3, 16), (4, 4, 5, 5, 5, 0, 12),
    (2, 3, 30, 30, 5, 0, 12)])
def test_fft_convolution_equals_conv2d_in_float64(channels, outputs, height, width, kernel, padding, tile):
    generator = torch.Generator().manual_seed(height * width + kernel)
    weight = torch.randn(outputs, channels, kernel, kernel, generator=generator, dtype=torch.float64)
    bias = torch.randn(outputs, generator=generator, dtype=torch.float64)
    x = torch.randn(1, channels, height, width, generator=generator, dtype=torch.float64)
    expected = F.conv2d(x, weight, bias, padding=padding)
    for layout in (torch.contiguous_format, torch.channels_last):
        got = fft_conv2d(x.contiguous(memory_format=layout), kernel_transform(weight, tile), bias, kernel, padding, tile)
        assert got.shape == expected.shape
        assert got.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-11)
    without_bias = fft_conv2d(x, kernel_transform(weight, tile), None, kernel, padding, tile)
    torch.testing.assert_close(without_bias, F.conv2d(x, weight, padding=padding), rtol=0, atol=1e-11)


def test_the_inverse_matrices_invert_the_real_fft_on_the_valid_outputs():
    tile, kernel = 12, 5
    signal = torch.randn(tile, tile, dtype=torch.float64)
    rows, columns = inverse_matrices(tile, kernel)
    spectrum = torch.fft.rfft2(signal)
    got = (columns @ (rows @ spectrum).T).real.T  # rows first, then the half-spectrum columns
    keep = valid_outputs(tile, kernel)
    torch.testing.assert_close(got, signal[:keep, :keep], rtol=0, atol=1e-12)


def test_fft_rounds_no_worse_than_the_direct_kernel_in_float32():
    # HiFT's layer 2 (96 -> 256, 5x5 on 69 x 69)
    for tile in (12, 16):
        fft, direct = float32_rounding(256, 96, 5, 69, 5, lambda x, weight: fft_conv2d(
            x, kernel_transform(weight, tile), None, 5, 0, tile))
        assert fft <= 1.5 * direct, (tile, fft, direct)


def test_the_tuner_offers_fft_for_large_stride_1_kernels_and_runs_it():
    offered = applicable_algorithms(nn.Conv2d(8, 8, 5), (1, 8, 30, 30), nnpack=False)
    assert {"fft_12", "fft_16"} <= set(offered)
    assert not {"fft_12", "fft_16"} & set(applicable_algorithms(nn.Conv2d(8, 8, 3), (1, 8, 30, 30), False))
    assert not {"fft_12", "fft_16"} & set(applicable_algorithms(nn.Conv2d(8, 8, 5, stride=2), (1, 8, 30, 30), False))
    assert not {"fft_12", "fft_16"} & set(applicable_algorithms(nn.Conv2d(8, 8, 5, groups=8), (1, 8, 30, 30), False))
    assert not {"fft_12", "fft_16"} & set(applicable_algorithms(nn.Conv2d(8, 8, 5), (2, 8, 30, 30), False))
    conv = nn.Conv2d(6, 5, 5, padding=2).eval()
    x = torch.randn(1, 6, 20, 20)
    with torch.inference_mode():
        expected = conv(x)
        for algorithm in ("fft_12", "fft_16"):
            torch.testing.assert_close(run_convolution(conv, x, algorithm, conv.weight, conv.bias), expected,
                                       rtol=1e-4, atol=1e-5)


def test_the_weight_forms_of_unchosen_algorithms_are_freed():
    from hift.deploy.fuse import drop_unused_weight_variants

    conv = nn.Conv2d(6, 5, 5).eval()
    x = torch.randn(1, 6, 20, 20)
    with torch.inference_mode():
        for algorithm in ("fft_12", "fft_16", "direct_nchw"):
            run_convolution(conv, x, algorithm, conv.weight, conv.bias)
    conv.algorithms = {(20, 20): "fft_16"}
    drop_unused_weight_variants(conv)
    assert [key[0] for key in conv._weight_variants] == ["fft_16"]
