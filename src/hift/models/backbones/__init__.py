"""Feature extractors that return three levels (high, middle, low resolution)."""

from __future__ import annotations

from torch import nn

from hift.models.backbones.alexnet import AlexNetBN


BACKBONES = ("alexnet", "efficientnet_lite0", "nanotrack_v3_mobilenet")


def build_backbone(name: str, pretrained: bool = False, weights: str = "", adjust_channels: int = 0) -> nn.Module:
    """Backbone by name; each has ``out_channels`` (three ints), ``stride`` (of its three maps) and
    returns three feature maps. ``weights``: the pretrained file where the backbone takes one from
    a path (NanoTrack v3's); ``adjust_channels``: width of the adjust neck where it has one (0: its default)."""
    if name == "alexnet":
        return AlexNetBN()
    if name == "efficientnet_lite0":
        from hift.models.backbones.efficientnet import EfficientNetLite0

        return EfficientNetLite0(pretrained=pretrained)
    if name == "nanotrack_v3_mobilenet":
        from hift.models.backbones.mobilenetv3 import NanoTrackV3MobileNet

        return NanoTrackV3MobileNet(pretrained=pretrained, weights=weights or None,
                                    **({"adjust_channels": adjust_channels} if adjust_channels else {}))
    raise ValueError(f"unknown backbone {name!r} (known: {', '.join(BACKBONES)})")
