"""NanoTrack v3's MobileNetV3-small trunk as a HiFT backbone: three levels at stride 16.

NanoTrack v3 (HonglinChu/SiamTrackers, Apache-2.0) trained this trunk for tracking on GOT-10k,
ImageNet VID, YouTube-BB, COCO, ImageNet DET and LaSOT. Its ``backbone.features.0..9`` are
MobileNetV3-small (Howard et al., 2019) with the usual block table, except that block 9 keeps
stride 1, so the trunk ends at stride 16. The module names here follow the weights file
(``features.N.conv.K``), so the file loads by name with every shape checked.

Levels for HiFT's hierarchy (all at stride 16, so template 127 -> 8 x 8, search 287 -> 18 x 18 and
each level's correlation is the 11 x 11 output grid itself):

- high: after block 6 (40 channels),
- middle: after block 8 (48 channels),
- low: after block 9 (96 channels).

Every convolution pads (k - 1) / 2, so search cell u sees crop pixel 16 u (the same map for the
template), and correlation offset m corresponds to a target at 16 m + 63 on the search crop: the
grid of :mod:`hift.models.grid`. Input is BGR 0..255 without normalisation, as NanoTrack (a pysot
descendant) feeds it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch
from torch import nn

WEIGHTS_FILE = "nanotrackv3_state_dict.pt"
WEIGHTS_ENV = "HIFT_NANOTRACK_V3_DIR"
TRUNK_PREFIX = "backbone."  # key prefix of the trunk in NanoTrack v3's state dict

# (kernel, expanded channels, output channels, squeeze-excite, hard-swish, stride) of blocks 1-9.
BLOCKS: Tuple[Tuple[int, int, int, bool, bool, int], ...] = (
    (3, 16, 16, True, False, 2),
    (3, 72, 24, False, False, 2),
    (3, 88, 24, False, False, 1),
    (5, 96, 40, True, True, 2),
    (5, 240, 40, True, True, 1),
    (5, 240, 40, True, True, 1),
    (5, 120, 48, True, True, 1),
    (5, 144, 48, True, True, 1),
    (5, 288, 96, True, True, 1),  # stride 2 in MobileNetV3; NanoTrack keeps stride 16
)
STEM_CHANNELS = 16
LEVEL_BLOCKS = (6, 8, 9)  # features.N whose outputs are the three levels


def _divisible(value: float, divisor: int = 8) -> int:
    """MobileNet's channel rounding: the nearest multiple of ``divisor``, never 10 % below ``value``."""
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    return rounded + divisor if rounded < 0.9 * value else rounded


class SqueezeExcite(nn.Module):
    """Channel attention: global mean -> Linear -> ReLU -> Linear -> hard sigmoid, times the input."""

    def __init__(self, channels: int, reduction: int = 4):
        super().__init__()
        hidden = _divisible(channels / reduction)
        self.avg_pool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(inplace=True),
                                nn.Linear(hidden, channels), nn.Hardsigmoid())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, channels = x.shape[:2]
        weight = self.fc(self.avg_pool(x).reshape(batch, channels)).reshape(batch, channels, 1, 1)
        return x * weight


def _activation(hard_swish: bool) -> nn.Module:
    return nn.Hardswish() if hard_swish else nn.ReLU(inplace=True)


class InvertedResidual(nn.Module):
    """MobileNetV3 block; ``conv`` indices match the weights file (SE/identity at the same place)."""

    def __init__(self, in_channels: int, kernel: int, hidden: int, out_channels: int,
                 squeeze_excite: bool, hard_swish: bool, stride: int):
        super().__init__()
        self.use_skip = stride == 1 and in_channels == out_channels
        depthwise = nn.Conv2d(hidden, hidden, kernel, stride, (kernel - 1) // 2, groups=hidden, bias=False)
        excite = SqueezeExcite(hidden) if squeeze_excite else nn.Identity()
        if in_channels == hidden:  # no expansion: depth-wise first
            layers = [depthwise, nn.BatchNorm2d(hidden), _activation(hard_swish), excite]
        else:
            layers = [nn.Conv2d(in_channels, hidden, 1, bias=False), nn.BatchNorm2d(hidden), _activation(hard_swish),
                      depthwise, nn.BatchNorm2d(hidden), excite, _activation(hard_swish)]
        layers += [nn.Conv2d(hidden, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels)]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(x) if self.use_skip else self.conv(x)


class MobileNetV3Trunk(nn.Module):
    """Stem + blocks 1-9 (``features``), returning the outputs of :data:`LEVEL_BLOCKS`."""

    def __init__(self):
        super().__init__()
        layers: List[nn.Module] = [nn.Sequential(nn.Conv2d(3, STEM_CHANNELS, 3, 2, 1, bias=False),
                                                 nn.BatchNorm2d(STEM_CHANNELS), nn.Hardswish())]
        channels = STEM_CHANNELS
        for kernel, hidden, out_channels, excite, hard_swish, stride in BLOCKS:
            layers.append(InvertedResidual(channels, kernel, hidden, out_channels, excite, hard_swish, stride))
            channels = out_channels
        self.features = nn.Sequential(*layers)

    def forward(self, image: torch.Tensor) -> List[torch.Tensor]:
        levels = []
        x = image
        for index, layer in enumerate(self.features):
            x = layer(x)
            if index in LEVEL_BLOCKS:
                levels.append(x)
        return levels


def default_weights_path() -> Optional[Path]:
    """``$HIFT_NANOTRACK_V3_DIR/nanotrackv3_state_dict.pt`` if the variable is set, else None."""
    env = os.environ.get(WEIGHTS_ENV)
    return Path(env) / WEIGHTS_FILE if env else None


def read_nanotrack_v3_state(path: Union[None, str, Path] = None) -> Dict[str, torch.Tensor]:
    """NanoTrack v3's whole state dict (``backbone.*``, ``neck.*``, ``ban_head.*``) from
    ``nanotrackv3_state_dict.pt`` (``{'epoch', 'state_dict'}``), loaded with ``weights_only``."""
    from hift.errors import CheckpointError, InputError

    if path is None:
        path = default_weights_path()
        if path is None:
            raise InputError(
                f"NanoTrack v3 weights not found: set model.backbone_weights to {WEIGHTS_FILE} "
                f"(or ${WEIGHTS_ENV} to its folder)")
    path = Path(path)
    if path.is_dir():
        path = path / WEIGHTS_FILE
    if not path.is_file():
        raise InputError(f"{path}: NanoTrack v3 weights file not found")
    try:
        data = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as error:  # a torch.load failure names no path: add it
        raise CheckpointError(f"{path}: not a NanoTrack v3 weights file ({type(error).__name__}: {error})") from None
    return nanotrack_v3_state(data, path)


def nanotrack_v3_state(data: Any, path: Union[str, Path]) -> Dict[str, torch.Tensor]:
    """The state dict of a loaded ``nanotrackv3_state_dict.pt`` (``{'epoch', 'state_dict'}`` or the
    bare dict), ``module.`` prefixes dropped; a CheckpointError naming ``path`` when it holds none."""
    from hift.errors import CheckpointError

    state = data.get("state_dict", data) if isinstance(data, Mapping) else None
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{path}: holds no state dict")
    return {k[len("module."):] if k.startswith("module.") else k: v for k, v in state.items()}


def load_strictly(module: nn.Module, state: Mapping[str, torch.Tensor], where: str, what: str, prefix: str = "") -> None:
    """``module.load_state_dict(state)`` after checking, in one line each, that every tensor of
    ``module`` is in ``state`` with its shape and that ``state`` holds no other key; ``prefix`` is
    how the keys read in the file (for the messages)."""
    from hift.errors import CheckpointError

    own = module.state_dict()
    missing = [k for k in own if k not in state]
    if missing:
        raise CheckpointError(f"{where}: {what} lacks {prefix}{missing[0]} (+{len(missing) - 1} more)")
    extra = [k for k in state if k not in own]
    if extra:
        raise CheckpointError(f"{where}: unexpected {what} key {prefix}{extra[0]} (+{len(extra) - 1} more)")
    for key, value in own.items():
        if tuple(state[key].shape) != tuple(value.shape):
            raise CheckpointError(f"{where}: {prefix}{key} has shape {tuple(state[key].shape)}, "
                                  f"the network {tuple(value.shape)}")
    module.load_state_dict(dict(state), strict=True)


def load_trunk(trunk: MobileNetV3Trunk, state: Mapping[str, torch.Tensor], where: str = "weights") -> None:
    """Copy ``backbone.features.*`` of NanoTrack v3's ``state`` into ``trunk``, strictly: every
    tensor of the trunk present with its shape, and no trunk key of the file left over."""
    theirs = {k[len(TRUNK_PREFIX):]: v for k, v in state.items() if k.startswith(TRUNK_PREFIX)}
    load_strictly(trunk, theirs, where, "NanoTrack v3 trunk", TRUNK_PREFIX)


class NanoTrackV3MobileNet(nn.Module):
    """HiFT backbone: BGR 0..255 in; the three levels of :class:`MobileNetV3Trunk` out (40, 48 and
    96 channels at stride 16), each followed by a 1 x 1 convolution + BatchNorm ("adjust" neck, new
    weights) to ``adjust_channels`` so that the depth-wise correlation has enough channels.

    ``stages()`` gives five groups for the trainer's freezing schedule, named like AlexNet's
    layers: 1 = stem + block 1 (stride 4), 2 = blocks 2-3 (stride 8), 3 = blocks 4-6 (the high
    level), 4 = blocks 7-8 (middle), 5 = block 9 (low). The adjust neck is not part of any stage
    (new weights: always trained).
    """

    stride = 16
    search_feature_origin = 0.0  # search cell u at crop pixel 16 u

    def __init__(self, pretrained: bool = False, weights: Union[None, str, Path] = None, adjust_channels: int = 96):
        super().__init__()
        self.trunk = MobileNetV3Trunk()
        if pretrained:
            state = read_nanotrack_v3_state(weights)
            load_trunk(self.trunk, state, where=str(weights or default_weights_path()))
        level_channels = [BLOCKS[i - 1][2] for i in LEVEL_BLOCKS]
        self.out_channels = (adjust_channels,) * 3
        self.adjust = nn.ModuleList(
            nn.Sequential(nn.Conv2d(c, adjust_channels, 1, bias=False), nn.BatchNorm2d(adjust_channels))
            for c in level_channels)

    def stages(self) -> List[List[nn.Module]]:
        features = list(self.trunk.features)
        return [features[0:2], features[2:4], features[4:7], features[7:9], features[9:10]]

    def adjust_levels(self, trunk_levels: Sequence[torch.Tensor]) -> List[torch.Tensor]:
        """The three levels from the trunk's outputs (the part that trains; the trunk may be
        frozen and its outputs computed once: :mod:`hift.training.feature_cache`)."""
        return [adjust(level) for adjust, level in zip(self.adjust, trunk_levels)]

    def forward(self, image: torch.Tensor) -> List[torch.Tensor]:
        return self.adjust_levels(self.trunk(image))
