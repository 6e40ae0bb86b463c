"""Winograd F(2x2, 3x3), an algorithm the fused path may choose per layer: its transforms are
exact rationals, it computes F.conv2d (float64 to 1e-12; float32 within 4 times the direct
kernel's error), and the tuner offers it, with NNPACK's one-thread variants, keeps the thread
count, and chooses the layers that take most of the time again in place."""

import time
from fractions import Fraction

import numpy as np
import pytest
import torch
from torch import nn
from torch.nn import functional as F

from conftest import float32_rounding
from hift.deploy.fuse import applicable_algorithms, run_convolution
from hift.deploy.winograd import (SCHEMES, WinogradScheme, bias_frequency, kernel_transform, winograd_conv2d,
                                  winograd_matrices)

F2_3 = SCHEMES["winograd_2x2_3x3"]


def test_the_transforms_are_lavin_and_grays_f2x2_3x3():
    a_t, g, b_t = winograd_matrices(F2_3)
    # the published matrices, up to the sign of the point at infinity (last column of A^T, last
    # row of B^T): the same products
    np.testing.assert_array_equal(a_t[:, :3], [[1, 1, 1], [0, 1, -1]])
    np.testing.assert_array_equal(g, [[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]])
    np.testing.assert_array_equal(b_t[:3], [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0]])
    np.testing.assert_array_equal(a_t[1, 3] * b_t[3], -1 * np.array([0, 1, 0, -1]))
    assert bias_frequency(F2_3) == 5


def test_inconsistent_points_are_refused():
    with pytest.raises(ValueError, match="needs 3 finite points"):
        winograd_matrices(WinogradScheme(2, 3, (Fraction(0), Fraction(1))))


@pytest.mark.parametrize("channels, outputs, height, width, padding", [
    (5, 7, 12, 12, 0), (6, 4, 11, 13, 1), (3, 8, 9, 10, 2), (16, 16, 30, 30, 0)])
def test_winograd_equals_conv2d_in_float64(channels, outputs, height, width, padding):
    generator = torch.Generator().manual_seed(height * width)
    weight = torch.randn(outputs, channels, 3, 3, generator=generator, dtype=torch.float64)
    bias = torch.randn(outputs, generator=generator, dtype=torch.float64)
    x = torch.randn(1, channels, height, width, generator=generator, dtype=torch.float64)
    expected = F.conv2d(x, weight, bias, padding=padding)
    for layout in (torch.contiguous_format, torch.channels_last):
        got = winograd_conv2d(x.contiguous(memory_format=layout), kernel_transform(weight, F2_3), bias, padding, F2_3)
        assert got.shape == expected.shape
        assert got.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)


def test_winograd_rounds_within_a_few_times_the_direct_kernel_in_float32():
    # HiFT's layer 4 (384 -> 384, 30 x 30)
    winograd, direct = float32_rounding(384, 384, 3, 30, 4, lambda x, weight: winograd_conv2d(
        x, kernel_transform(weight, F2_3), None, 0, F2_3))
    assert winograd <= 4 * direct, (winograd, direct)


def test_the_tuner_offers_winograd_for_3x3_stride_1_only():
    offered = applicable_algorithms(nn.Conv2d(8, 8, 3, padding=1), (1, 8, 11, 11), nnpack=False)
    assert "winograd_2x2_3x3" in offered
    assert "winograd_2x2_3x3" not in applicable_algorithms(nn.Conv2d(8, 8, 3, stride=2), (1, 8, 11, 11), False)
    assert "winograd_2x2_3x3" not in applicable_algorithms(nn.Conv2d(8, 8, 5), (1, 8, 11, 11), False)
    assert "winograd_2x2_3x3" not in applicable_algorithms(nn.Conv2d(8, 8, 3), (2, 8, 11, 11), False)
    nnpack = applicable_algorithms(nn.Conv2d(8, 8, 5), (1, 8, 11, 11), nnpack=True)
    assert {"nnpack", "nnpack_1thread"} <= set(nnpack)


def test_a_one_thread_algorithm_gives_the_same_values_and_restores_the_thread_count():
    conv = nn.Conv2d(6, 5, 3).eval()
    x = torch.randn(1, 6, 10, 10)
    threads = torch.get_num_threads()
    with torch.inference_mode():
        expected = run_convolution(conv, x, "winograd_2x2_3x3", conv.weight, conv.bias)
        assert torch.equal(run_convolution(conv, x, "winograd_2x2_3x3_1thread", conv.weight, conv.bias), expected)
    assert torch.get_num_threads() == threads


def test_the_layers_that_take_most_time_are_chosen_again_in_place():
    from hift.deploy.fuse import choose_in_place

    big, small = nn.Conv2d(4, 4, 3), nn.Conv2d(4, 4, 3)
    big.algorithms, small.algorithms = {(8, 8): "direct"}, {(8, 8): "direct"}
    tried = []

    def step():  # in place, "direct" of the big layer costs the step 20 ms more (a layout change, say)
        tried.append((big.algorithms[(8, 8)], small.algorithms[(8, 8)]))
        time.sleep(0.021 if big.algorithms[(8, 8)] == "direct" else 0.001)

    def entry(seconds, error_ratios):
        return {"algorithm": "direct", "measured": {name: {"seconds": s, "error_ratio": e}
                                                    for name, s, e in zip(("direct", "direct_nchw", "nnpack"), seconds, error_ratios)}}

    big_entry = entry((1.0, 1.2, 0.5), (1.0, 1.0, 50.0))   # nnpack: fast alone but inaccurate
    small_entry = entry((0.01, 0.012, 0.01), (1.0, 1.0, 1.0))
    choose_in_place([(big, (8, 8), big_entry), (small, (8, 8), small_entry)], step)
    assert big_entry["algorithm"] == big.algorithms[(8, 8)] == "direct_nchw"
    assert set(big_entry["in_place_ms"]) == {"direct", "direct_nchw"}  # the inaccurate one is not tried
    assert big_entry["in_place_ms"]["direct"] > big_entry["in_place_ms"]["direct_nchw"] + 10
    assert "in_place_ms" not in small_entry and small.algorithms[(8, 8)] == "direct"  # under the share
    assert {small_algorithm for _, small_algorithm in tried} == {"direct"}


class _FakeClock:
    """Stands for the ``time`` module in :mod:`hift.deploy.fuse`: ``perf_counter`` reads a clock
    that only a step advances, by exactly the milliseconds it is said to take (no real timing)."""

    def __init__(self):
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now

    def advance_ms(self, ms: float) -> None:
        self.now += ms / 1e3


def test_in_place_keeps_the_choice_made_alone_unless_another_is_clearly_faster(monkeypatch):
    from hift.deploy import tuning
    from hift.deploy.fuse import IN_PLACE_MARGIN, choose_in_place

    clock = _FakeClock()
    monkeypatch.setattr(tuning, "time", clock)  # where the in-place choice times the steps
    conv = nn.Conv2d(4, 4, 3)
    conv.algorithms = {(8, 8): "winograd_2x2_3x3"}
    step_ms = {"winograd_2x2_3x3": 20.0, "direct": 20.0 * (1 - IN_PLACE_MARGIN / 3)}  # within noise

    def step():
        clock.advance_ms(step_ms[conv.algorithms[(8, 8)]])

    measured = {"direct": {"seconds": 1.0, "error_ratio": 1.0}, "winograd_2x2_3x3": {"seconds": 0.5, "error_ratio": 2.0}}
    entry = {"algorithm": "winograd_2x2_3x3", "measured": measured}
    choose_in_place([(conv, (8, 8), entry)], step)
    assert entry["algorithm"] == "winograd_2x2_3x3"
    step_ms["direct"] = 10.0  # clearly faster in place: it wins
    entry = {"algorithm": "winograd_2x2_3x3", "measured": measured}
    choose_in_place([(conv, (8, 8), entry)], step)
    assert entry["algorithm"] == "direct"
