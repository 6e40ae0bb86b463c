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
