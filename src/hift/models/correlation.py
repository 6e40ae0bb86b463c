"""Depth-wise cross-correlation of search features with template features."""

from __future__ import annotations

import torch
from torch.nn import functional as F


def depthwise_xcorr(search: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
    """Correlate each channel of ``search`` (B, C, Hx, Wx) with the same channel of ``template``
    (B, C, Hz, Wz), per sample: output (B, C, Hx - Hz + 1, Wx - Wz + 1)."""
    batch, channels = template.shape[:2]
    if template.shape[0] != search.shape[0]:
        template = template.expand(search.shape[0], -1, -1, -1)
        batch = search.shape[0]
    if batch == 1:
        # no reshape of the search map: reshaping a channels_last map gives its batch dimension a
        # stride that oneDNN takes for NCHW, which costs a copy and an NCHW output
        return F.conv2d(search, template.reshape(channels, 1, template.shape[2], template.shape[3]), groups=channels)
    out = F.conv2d(
        search.reshape(1, batch * channels, search.shape[2], search.shape[3]),
        template.reshape(batch * channels, 1, template.shape[2], template.shape[3]),
        groups=batch * channels,
    )
    return out.reshape(batch, channels, out.shape[2], out.shape[3])


def depthwise_xcorr_fft(search: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
    """The same correlation through the FFT (circular correlation cropped to the valid part).

    Equal to :func:`depthwise_xcorr` to float rounding (about 1e-6 relative); used in training,
    where the grouped convolution's backward pass is about four times slower on a CPU.
    """
    height, width = search.shape[-2:]
    out_h, out_w = height - template.shape[-2] + 1, width - template.shape[-1] + 1
    spectrum = torch.fft.rfft2(search.float(), s=(height, width)) * torch.fft.rfft2(template.float(), s=(height, width)).conj()
    return torch.fft.irfft2(spectrum, s=(height, width))[..., :out_h, :out_w].to(search.dtype)


def correlate(search: torch.Tensor, template: torch.Tensor, training: bool) -> torch.Tensor:
    """Depth-wise correlation: the FFT form when gradients flow in training, else the exact
    grouped convolution (which the reference equivalence and exported graphs use)."""
    if training and torch.is_grad_enabled() and (search.requires_grad or template.requires_grad):
        return depthwise_xcorr_fft(search, template)
    return depthwise_xcorr(search, template)


class PointwiseCorrelation(torch.nn.Module):
    """Point-wise correlation (LightTrack's and NanoTrack's, beside HiFT's depth-wise one): every
    template cell's dot product with every search cell, one map per template cell, so that the
    maps keep where on the template a search cell matches, which the depth-wise correlation sums
    away. A 2 x 2 depth-wise convolution + BN + ReLU centres the maps on the depth-wise
    correlation's windows, a crop brings them to its size and a 1 x 1 convolution to its channels.
    That convolution starts at zero, so a network with this branch added first computes what it
    computed without it (a trained checkpoint fine-tunes from where it was).

    ``normalised``: the convolution (no bias, default initialisation) is followed by a BN whose
    scale and shift start at zero instead, so the branch still starts at zero but its output
    keeps a BN's unit scale as it grows (for adding to a normalised map; ``ModelConfig.pointwise_join``)."""

    def __init__(self, template_cells: int, out_channels: int, normalised: bool = False):
        super().__init__()
        self.centre = torch.nn.Sequential(
            torch.nn.Conv2d(template_cells, template_cells, 2, groups=template_cells, bias=False),
            torch.nn.BatchNorm2d(template_cells), torch.nn.ReLU(inplace=True))
        self.project = torch.nn.Conv2d(template_cells, out_channels, 1, bias=not normalised)
        if normalised:
            self.scale = torch.nn.BatchNorm2d(out_channels)
            torch.nn.init.zeros_(self.scale.weight)
        else:
            self.scale = torch.nn.Identity()
            torch.nn.init.zeros_(self.project.weight)
            torch.nn.init.zeros_(self.project.bias)

    def forward(self, search: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
        """(B, C, Hx, Wx) search and (B, C, Hz, Wz) template maps (Hz, Wz even) -> (B, out, Hx - Hz + 1,
        Wx - Wz + 1), cell (i, j) about the centre of the depth-wise correlation's window (i, j)."""
        template_batch, channels, template_height, template_width = template.shape
        kernel = template.reshape(template_batch, channels, -1).transpose(1, 2)  # (B, cells, C)
        maps = torch.matmul(kernel, search.reshape(search.shape[0], channels, -1))  # (B, cells, Hx Wx)
        maps = self.centre(maps.reshape(search.shape[0], -1, *search.shape[-2:]) / channels ** 0.5)
        # the 2 x 2 output k covers search cells k, k + 1: the window i + (Hz - 1) / 2 is output i + Hz / 2 - 1
        top, left = template_height // 2 - 1, template_width // 2 - 1
        height, width = search.shape[-2] - template_height + 1, search.shape[-1] - template_width + 1
        return self.scale(self.project(maps[..., top:top + height, left:left + width]))
