"""NanoTrack v3 (HonglinChu/SiamTrackers, Apache-2.0): the network, for the peer tracker and as a
distillation teacher.

Trunk: :class:`~hift.models.backbones.mobilenetv3.MobileNetV3Trunk` (block 9's 96 channels), whose
output goes straight into the head: the weights file also holds a neck (1 x 1 convolution +
BatchNorm 96 -> 96), but it was never trained (its BatchNorm still has its initial statistics,
mean 0, variance 1, no batches tracked), the authors' tracker does not call it and their backbone
ONNX export ends at the trunk; it is loaded, for a strict check of the file, and not used. Head: a
SiamBAN-style head that runs two correlations per branch (classification, box) and merges them:

- point-wise: every template cell (8 x 8 = 64) against every search cell, a channel attention over
  the 64 maps, then a 2 x 2 depth-wise and a 1 x 1 convolution;
- depth-wise: the template's central 4 x 4 cells, padded by one cell;

then a tower of six (3 x 3 depth-wise + 1 x 1) blocks and a 1 x 1 output: two class logits and four
box distances (exp of the output; crop pixels left, top, right, bottom of the cell).

Geometry: with a search crop of S pixels (stride-16 map of (S + 1) / 16 cells), output cell j sits
at crop pixel 16 j + 15 (on the published 255 crop: 15 x 15 cells, the centre cell 7 at 127). A
287 crop gives 17 x 17 cells, of which cells 3..13 are HiFT's 11 x 11 grid (16 i + 63).
Input: BGR 0..255, template 127 x 127.
"""

from __future__ import annotations

from typing import Dict, Mapping, Tuple

import torch
from torch import nn
from torch.nn import functional as F

from hift.models.backbones.mobilenetv3 import MobileNetV3Trunk, load_strictly

CHANNELS = 96
TEMPLATE_CELLS = 64  # 8 x 8 template map: the point-wise correlation's channels
TOWER_BLOCKS = 6
OUTPUT_STRIDE = 16
OUTPUT_OFFSET = 15  # crop pixel of output cell 0
#: first output cell of a 287 search crop that is HiFT's grid cell 0
HIFT_GRID_START = 3


def _conv_bn(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 1), nn.BatchNorm2d(out_channels))


class DepthwiseCorrelation(nn.Module):
    """1 x 1 conv + BN on both inputs, then the per-channel correlation padded by one cell."""

    def __init__(self, channels: int = CHANNELS):
        super().__init__()
        self.conv_kernel = _conv_bn(channels, channels)
        self.conv_search = _conv_bn(channels, channels)

    def forward(self, template: torch.Tensor, search: torch.Tensor) -> torch.Tensor:
        kernel, search = self.conv_kernel(template), self.conv_search(search)
        batch, channels = kernel.shape[:2]
        out = F.conv2d(search.reshape(1, batch * channels, *search.shape[-2:]),
                       kernel.reshape(batch * channels, 1, *kernel.shape[-2:]), padding=1, groups=batch * channels)
        return out.reshape(batch, channels, *out.shape[-2:])


class ChannelAttention(nn.Module):
    """x times sigmoid(1x1 conv(ReLU(1x1 conv(global mean of x))))."""

    def __init__(self, channels: int = TEMPLATE_CELLS):
        super().__init__()
        self.fc1 = nn.Conv2d(channels, channels, 1)
        self.fc2 = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(self.fc2(F.relu(self.fc1(x.mean(dim=(2, 3), keepdim=True)))))


class PointwiseCorrelation(nn.Module):
    """1 x 1 conv + BN on both inputs; every template cell's dot product with every search cell
    (one map per template cell), channel attention, 2 x 2 depth-wise conv + BN + ReLU6, 1 x 1 conv + BN."""

    def __init__(self, channels: int = CHANNELS, cells: int = TEMPLATE_CELLS):
        super().__init__()
        self.CA_layer = ChannelAttention(cells)
        self.conv_kernel = _conv_bn(channels, channels)
        self.conv_search = _conv_bn(channels, channels)
        self.conv = nn.Sequential(nn.Conv2d(cells, cells, 2, groups=cells, bias=False), nn.BatchNorm2d(cells),
                                  nn.ReLU6(inplace=True), nn.Conv2d(cells, cells, 1), nn.BatchNorm2d(cells))

    def forward(self, template: torch.Tensor, search: torch.Tensor) -> torch.Tensor:
        kernel, search = self.conv_kernel(template), self.conv_search(search)
        batch, channels, height, width = search.shape
        maps = torch.matmul(kernel.reshape(batch, channels, -1).transpose(1, 2), search.reshape(batch, channels, -1))
        return self.conv(self.CA_layer(maps.reshape(batch, -1, height, width)))


def _tower(channels: int = CHANNELS, blocks: int = TOWER_BLOCKS) -> nn.Sequential:
    layers = []
    for _ in range(blocks):
        layers += [nn.Conv2d(channels, channels, 3, padding=1, groups=channels, bias=False), nn.BatchNorm2d(channels),
                   nn.ReLU6(inplace=True), nn.Conv2d(channels, channels, 1, bias=False), nn.BatchNorm2d(channels)]
    return nn.Sequential(*layers)


class BANHead(nn.Module):
    """NanoTrack v3's head (module names as in its weights file, ``ban_head.*``)."""

    def __init__(self, channels: int = CHANNELS):
        super().__init__()
        self.corr_dw_reg = DepthwiseCorrelation(channels)
        self.corr_pw_reg = PointwiseCorrelation(channels)
        self.corr_dw_cls = DepthwiseCorrelation(channels)
        self.corr_pw_cls = PointwiseCorrelation(channels)
        self.cls_tower = _tower(channels)
        self.bbox_tower = _tower(channels)
        self.cls_logits = nn.Sequential(nn.Conv2d(channels, 2, 1))
        self.bbox_pred = nn.Sequential(nn.Conv2d(channels, 4, 1))
        self.down_reg = nn.Sequential(nn.Conv2d(channels + TEMPLATE_CELLS, channels, 1))
        self.down_cls = nn.Sequential(nn.Conv2d(channels + TEMPLATE_CELLS, channels, 1))

    def forward(self, template: torch.Tensor, search: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        centre = template[:, :, 2:6, 2:6] if template.shape[-1] > 4 else template
        regression = self.down_reg(torch.cat([self.corr_pw_reg(template, search), self.corr_dw_reg(centre, search)], 1))
        classification = self.down_cls(torch.cat([self.corr_pw_cls(template, search), self.corr_dw_cls(centre, search)], 1))
        logits = self.cls_logits(self.cls_tower(classification))
        distances = torch.exp(self.bbox_pred(self.bbox_tower(regression)))
        return logits, distances


class Neck(nn.Module):
    def __init__(self, channels: int = CHANNELS):
        super().__init__()
        self.downsample = nn.Sequential(nn.Conv2d(channels, channels, 1, bias=False), nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.downsample(x)


class _Backbone(nn.Module):
    """``backbone.features.*`` of the weights file: the trunk's modules under the same names."""

    def __init__(self):
        super().__init__()
        self.features = MobileNetV3Trunk().features


class NanoTrackV3(nn.Module):
    """The whole network: ``features(crop)`` -> trunk output (B, 96, n, n) (the untrained neck is
    skipped, see the module docstring);
    ``head(template_features, search_features)`` -> (logits (B, 2, m, m), distances (B, 4, m, m))."""

    def __init__(self):
        super().__init__()
        self.backbone = _Backbone()
        self.neck = Neck()
        self.ban_head = BANHead()

    def features(self, image: torch.Tensor) -> torch.Tensor:
        return self.backbone.features(image)

    def head(self, template_features: torch.Tensor, search_features: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        return self.ban_head(template_features, search_features)

    def forward(self, template: torch.Tensor, search: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        return self.head(self.features(template), self.features(search))


def nanotrack_v3_from_state(state: Mapping[str, torch.Tensor], where: str = "weights") -> NanoTrackV3:
    """NanoTrack v3 with ``state`` (the weights file's state dict) loaded strictly, in eval mode."""
    model = NanoTrackV3()
    load_strictly(model, state, where, "NanoTrack v3 network")
    return model.eval()


def output_positions(size: int) -> torch.Tensor:
    """Crop pixel (x = y) of each of ``size`` output cells along one axis: 16 j + 15."""
    return OUTPUT_STRIDE * torch.arange(size, dtype=torch.float32) + OUTPUT_OFFSET


def on_hift_grid(logits: torch.Tensor, distances: torch.Tensor, grid: int = 11) -> Dict[str, torch.Tensor]:
    """Teacher outputs of a 287 search crop (17 x 17 cells) on HiFT's 11 x 11 grid:
    ``score`` (B, 1, 11, 11) foreground probability and ``distances`` (B, 4, 11, 11) in crop pixels,
    reordered to HiFT's (left, right, top, bottom)."""
    start = HIFT_GRID_START
    window = (slice(None), slice(None), slice(start, start + grid), slice(start, start + grid))
    score = torch.softmax(logits, dim=1)[:, 1:2][window]
    left, top, right, bottom = distances[window].unbind(1)
    return {"score": score, "distances": torch.stack([left, right, top, bottom], dim=1)}
