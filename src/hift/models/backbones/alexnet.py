"""AlexNet with BatchNorm, as in pysot / HiFT (channels 96-256-384-384-256, no padding)."""

from __future__ import annotations

from typing import List

import torch
from torch import nn


class AlexNetBN(nn.Module):
    """Returns the outputs of layers 3, 4 and 5 (template 127 -> 10/8/6, search 287 -> 30/28/26).

    Layer 5 has no ReLU, as in the published model. Layers 1-2 are frozen in published training;
    freezing is the trainer's job (see hift.training), not fixed here.
    """

    out_channels = (384, 384, 256)
    stride = 8

    def __init__(self):
        super().__init__()
        self.layer1 = nn.Sequential(
            nn.Conv2d(3, 96, kernel_size=11, stride=2), nn.BatchNorm2d(96),
            nn.MaxPool2d(kernel_size=3, stride=2), nn.ReLU(inplace=True),
        )
        self.layer2 = nn.Sequential(
            nn.Conv2d(96, 256, kernel_size=5), nn.BatchNorm2d(256),
            nn.MaxPool2d(kernel_size=3, stride=2), nn.ReLU(inplace=True),
        )
        self.layer3 = nn.Sequential(nn.Conv2d(256, 384, kernel_size=3), nn.BatchNorm2d(384), nn.ReLU(inplace=True))
        self.layer4 = nn.Sequential(nn.Conv2d(384, 384, kernel_size=3), nn.BatchNorm2d(384), nn.ReLU(inplace=True))
        self.layer5 = nn.Sequential(nn.Conv2d(384, 256, kernel_size=3), nn.BatchNorm2d(256))

    def stages(self) -> List[nn.Module]:
        return [self.layer1, self.layer2, self.layer3, self.layer4, self.layer5]

    def forward(self, image: torch.Tensor) -> List[torch.Tensor]:
        x = self.layer2(self.layer1(image))
        high = self.layer3(x)
        middle = self.layer4(high)
        low = self.layer5(middle)
        return [high, middle, low]
