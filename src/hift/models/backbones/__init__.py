"""Feature extractors that return three levels (high, middle, low resolution)."""

from __future__ import annotations

from torch import nn

from hift.models.backbones.alexnet import AlexNetBN


def build_backbone(name: str, pretrained: bool = False) -> nn.Module:
    """Backbone by name; each has ``out_channels`` (three ints) and returns three feature maps."""
    if name == "alexnet":
        return AlexNetBN()
    if name == "efficientnet_lite0":
        from hift.models.backbones.efficientnet import EfficientNetLite0

        return EfficientNetLite0(pretrained=pretrained)
    raise ValueError(f"unknown backbone {name!r} (known: alexnet, efficientnet_lite0)")
