"""Feature extractors that return three levels (high, middle, low resolution)."""

from __future__ import annotations

from typing import Callable, Dict

from torch import nn

from hift.models.backbones.alexnet import AlexNetBN


def _alexnet(pretrained: bool, weights: str, adjust_channels: int) -> nn.Module:
    return AlexNetBN()


def _efficientnet_lite0(pretrained: bool, weights: str, adjust_channels: int) -> nn.Module:
    from hift.models.backbones.efficientnet import EfficientNetLite0

    return EfficientNetLite0(pretrained=pretrained)


def _nanotrack_v3_mobilenet(pretrained: bool, weights: str, adjust_channels: int) -> nn.Module:
    from hift.models.backbones.mobilenetv3 import NanoTrackV3MobileNet

    return NanoTrackV3MobileNet(pretrained=pretrained, weights=weights or None,
                                **({"adjust_channels": adjust_channels} if adjust_channels else {}))


#: backbone name -> builder(pretrained, weights, adjust_channels)
BACKBONE_BUILDERS: Dict[str, Callable[[bool, str, int], nn.Module]] = {
    "alexnet": _alexnet,
    "efficientnet_lite0": _efficientnet_lite0,
    "nanotrack_v3_mobilenet": _nanotrack_v3_mobilenet,
}
BACKBONES = tuple(BACKBONE_BUILDERS)


def build_backbone(name: str, pretrained: bool = False, weights: str = "", adjust_channels: int = 0) -> nn.Module:
    """Backbone by name; each has ``out_channels`` (three ints), ``stride`` (of its three maps) and
    returns three feature maps. ``weights``: the pretrained file where the backbone takes one from
    a path (NanoTrack v3's); ``adjust_channels``: width of the adjust neck where it has one (0: its default)."""
    builder = BACKBONE_BUILDERS.get(name)
    if builder is None:
        raise ValueError(f"unknown backbone {name!r} (known: {', '.join(BACKBONES)})")
    return builder(pretrained, weights, adjust_channels)
