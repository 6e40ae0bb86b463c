"""Output heads on the 192 x 11 x 11 map: box regression and the two classifications."""

from __future__ import annotations

from typing import Dict

import torch
from torch import nn


def _tower(channels: int, groups: int, depth: int = 3) -> nn.Sequential:
    layers = []
    for _ in range(depth):
        layers += [nn.Conv2d(channels, channels, 3, padding=1), nn.GroupNorm(groups, channels), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class HiFTHead(nn.Module):
    """Regression tower -> ``loc`` (4 channels: left, right, top, bottom, tanh-encoded);
    classification tower -> ``cls1`` (2-class logits) and ``cls2`` (one logit, circular label)."""

    def __init__(self, channels: int = 192, groups: int = 32):
        super().__init__()
        self.regression_tower = _tower(channels, groups)
        self.box_output = nn.Conv2d(channels, 4, 3, padding=1)
        self.classification_tower = _tower(channels, groups)
        self.cls1_output = nn.Conv2d(channels, 2, 3, padding=1)
        self.cls2_output = nn.Conv2d(channels, 1, 3, padding=1)

    def forward(self, features: torch.Tensor) -> Dict[str, torch.Tensor]:
        classification = self.classification_tower(features)
        return {
            "cls1": self.cls1_output(classification),
            "cls2": self.cls2_output(classification),
            "loc": self.box_output(self.regression_tower(features)),
        }
