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
    out = F.conv2d(
        search.reshape(1, batch * channels, search.shape[2], search.shape[3]),
        template.reshape(batch * channels, 1, template.shape[2], template.shape[3]),
        groups=batch * channels,
    )
    return out.reshape(batch, channels, out.shape[2], out.shape[3])
