"""The HiFT network: backbone, per-level correlation, hierarchical feature transformer, heads.

Input pixels are BGR float 0..255 without mean/std normalisation (published convention).
Template 127 x 127, search 287 x 287; outputs on an 11 x 11 grid.

Ablation variants (``ModelConfig.variant``), the rows of the paper's ablation table as we read it:
- ``baseline``: no transformer, the three down-sampled correlation maps summed into the heads;
- ``ot``: a standard transformer with learned object queries over the summed levels;
- ``ft``: the feature-map transformer without the modulation layer;
- ``hft_pe``: HiFT with the position encoding also added to the low-resolution map;
- ``hft_rl``: HiFT trained with the rectangle label (the network is HiFT's; the label differs);
- ``hift``: the full model.
"""

from __future__ import annotations

from functools import partial
from typing import Callable, Dict, List, NamedTuple, Optional

import torch
from torch import nn

from hift.models.backbones import build_backbone
from hift.models.config import ModelConfig
from hift.models.correlation import PointwiseCorrelation, correlate
from hift.models.heads import HiFTHead
from hift.models.transformer import HierarchicalFeatureTransformer, ObjectQueryTransformer, map_to_sequence


def _downsample(in_channels: int, out_channels: int, stride: int = 2) -> nn.Sequential:
    # Stride-8 backbones: 21 x 21 correlation map -> 11 x 11, as the published conv 3x3 stride 2
    # (no bias) + BN + ReLU. Stride-16 backbones correlate to 11 x 11 already: the same layer at stride 1.
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class PositionEmbedding(nn.Module):
    """Learned 2-D position embedding: at cell (i, j), column table row j then row table row i."""

    def __init__(self, channels: int, table_size: int = 50):
        super().__init__()
        self.column = nn.Embedding(table_size, channels // 2)
        self.row = nn.Embedding(table_size, channels // 2)
        nn.init.uniform_(self.column.weight)
        nn.init.uniform_(self.row.weight)

    def forward(self, height: int, width: int) -> torch.Tensor:
        """Embedding map (1, C, H, W)."""
        columns = self.column.weight[:width]
        rows = self.row.weight[:height]
        grid = torch.cat([columns[None, :, :].expand(height, -1, -1), rows[:, None, :].expand(-1, width, -1)], dim=-1)
        return grid.permute(2, 0, 1)[None]


def _no_transformer(config: ModelConfig) -> Optional[nn.Module]:
    return None


def _hierarchical_transformer(config: ModelConfig, modulation: bool) -> nn.Module:
    return HierarchicalFeatureTransformer(
        config.d_model, config.num_heads, config.num_encoder_layers, config.num_decoder_layers,
        config.feedforward_dim, config.dropout, config.modulation_hidden, config.modulation_layout,
        use_modulation=modulation,
    )


def _object_query_transformer(config: ModelConfig) -> nn.Module:
    return ObjectQueryTransformer(config.d_model, config.num_heads, config.num_encoder_layers,
                                  config.num_decoder_layers, config.feedforward_dim, config.dropout)


def _sum_levels(model: "HiFT", high: torch.Tensor, middle: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
    """The baseline: the three down-sampled correlation maps summed, no transformer."""
    return high + middle + low


def _object_queries(model: "HiFT", high: torch.Tensor, middle: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
    """A standard transformer with learned object queries over the summed levels."""
    batch, channels, height, width = low.shape
    position = model.position(height, width)
    source = map_to_sequence(high + middle + low)
    output = model.transformer(source, map_to_sequence(position.expand(batch, -1, -1, -1)))
    return output.permute(1, 2, 0).reshape(batch, channels, height, width)


def _hierarchical(model: "HiFT", high: torch.Tensor, middle: torch.Tensor, low: torch.Tensor,
                  position_on_low: bool = False) -> torch.Tensor:
    """The feature-map transformer over the three levels, the position encoding on the high and
    middle maps (and on the low one with ``position_on_low``)."""
    batch, channels, height, width = low.shape
    position = model.position(height, width)
    low_input = low + position if position_on_low else low
    output = model.transformer(map_to_sequence(high + position), map_to_sequence(middle + position),
                               map_to_sequence(low_input))
    return output.permute(1, 2, 0).reshape(batch, channels, height, width)


class Variant(NamedTuple):
    """An ablation variant: the transformer it builds from the config (None: none) and how it fuses
    the three down-sampled correlation maps (B, C, H, W) into the heads' input (B, C, H, W)."""

    transformer: Callable[[ModelConfig], Optional[nn.Module]]
    fuse: Callable[..., torch.Tensor]


#: ``ModelConfig.variant`` -> Variant (see the module docstring for what each is)
VARIANTS: Dict[str, Variant] = {
    "baseline": Variant(_no_transformer, _sum_levels),
    "ot": Variant(_object_query_transformer, _object_queries),
    "ft": Variant(partial(_hierarchical_transformer, modulation=False), _hierarchical),
    "hft_pe": Variant(partial(_hierarchical_transformer, modulation=True), partial(_hierarchical, position_on_low=True)),
    "hft_rl": Variant(partial(_hierarchical_transformer, modulation=True), _hierarchical),
    "hift": Variant(partial(_hierarchical_transformer, modulation=True), _hierarchical),
}


def variant_of(name: str) -> Variant:
    """The variant called ``name``; an unknown name is a ValueError listing the known ones."""
    if name not in VARIANTS:
        raise ValueError(f"unknown model variant {name!r} (known: {', '.join(VARIANTS)})")
    return VARIANTS[name]


class HiFT(nn.Module):
    """HiFT network. ``extract`` runs the backbone; ``head`` the rest on (search, template) features."""

    def __init__(self, config: ModelConfig = None):
        super().__init__()
        self.config = config = config or ModelConfig()
        self.backbone = build_backbone(config.backbone, config.backbone_pretrained, config.backbone_weights,
                                       config.backbone_adjust_channels)
        high_channels, middle_channels, low_channels = self.backbone.out_channels
        d_model = config.d_model
        stride = 2 if self.feature_stride == 8 else 1
        self.downsample_high = _downsample(high_channels, d_model, stride)
        self.downsample_middle = _downsample(middle_channels, d_model, stride)
        self.downsample_low = _downsample(low_channels, d_model, stride)
        self.position = PositionEmbedding(d_model, config.position_table_size)
        self.variant = variant_of(config.variant)
        self.transformer = self.variant.transformer(config)
        self.head = HiFTHead(d_model, config.head_groups)
        on_features = config.pointwise_join == "features"
        self.pointwise_low = (PointwiseCorrelation(self._template_cells(), d_model if on_features else low_channels,
                                                   normalised=on_features)
                              if config.pointwise_correlation else None)
        # The FFT form of the correlation when gradients flow (faster backward on a CPU, equal to
        # rounding); False keeps the exact grouped convolution in training too (the training
        # config's ``correlation`` sets it; not part of the architecture).
        self.fft_correlation_in_training = True
        nn.init.normal_(self.downsample_high[0].weight, std=0.01)  # as published

    @property
    def feature_stride(self) -> int:
        """Stride (crop pixels per cell) of the backbone's three maps: 8 or 16."""
        return int(getattr(self.backbone, "stride", 8))

    @property
    def search_feature_origin(self) -> Optional[float]:
        """Crop pixel of search feature cell 0 (cell u at stride x u + origin), as the backbone
        declares it; None when it declares none (its maps are centred on the crop)."""
        return getattr(self.backbone, "search_feature_origin", None)

    def _template_cells(self) -> int:
        """Cells of the low-resolution template map of a 127 crop (one backbone pass in eval mode,
        so that no BatchNorm statistics move)."""
        was_training = self.backbone.training
        self.backbone.eval()
        with torch.no_grad():
            low = self.backbone(torch.zeros(1, 3, 127, 127))[-1]
        self.backbone.train(was_training)
        if low.shape[-1] % 2 or low.shape[-2] % 2:
            raise ValueError(f"pointwise_correlation needs a template map of even sides, got {tuple(low.shape[-2:])}")
        return int(low.shape[-2] * low.shape[-1])

    def extract(self, image: torch.Tensor) -> List[torch.Tensor]:
        """Backbone features (high, middle, low resolution) of a template or search crop."""
        return self.backbone(image)

    def head_forward(self, search_features: List[torch.Tensor], template_features: List[torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Correlation, transformer and heads: dict of ``cls1`` (B,2,11,11), ``cls2`` (B,1,11,11), ``loc`` (B,4,11,11)."""
        fft = self.training and self.fft_correlation_in_training
        maps = [correlate(search, template, fft) for search, template in zip(search_features, template_features)]
        pointwise = (self.pointwise_low(search_features[-1], template_features[-1])
                     if self.pointwise_low is not None else None)
        if pointwise is not None and self.config.pointwise_join == "correlation":
            maps[-1] = maps[-1] + pointwise
        high, middle, low = (downsample(level) for downsample, level in
                             zip((self.downsample_high, self.downsample_middle, self.downsample_low), maps))
        if pointwise is not None and self.config.pointwise_join == "features":
            low = low + pointwise
        fused = self.variant.fuse(self, high, middle, low)
        return self.head(fused)

    @property
    def has_frozen_trunk_split(self) -> bool:
        """True when the backbone is a trunk plus trained adjust layers (``trunk`` and
        ``adjust_levels``), so that the trunk's outputs can be computed apart."""
        return hasattr(self.backbone, "trunk") and hasattr(self.backbone, "adjust_levels")

    def forward_from_trunk(self, template_levels: List[torch.Tensor], search_levels: List[torch.Tensor]) -> Dict[str, torch.Tensor]:
        """:meth:`forward` from the trunk's outputs of both crops (see :attr:`has_frozen_trunk_split`)."""
        template_features = self.backbone.adjust_levels(template_levels)
        return self.head_forward(self.backbone.adjust_levels(search_levels), template_features)

    def forward(self, template: torch.Tensor, search: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Raw outputs for a batch of (template, search) crops, as used in training. The backbone
        sees the templates first, then the search crops (the published order, which decides how
        training-mode BatchNorm updates its running statistics)."""
        template_features = self.extract(template)
        return self.head_forward(self.extract(search), template_features)


def build_model(config: ModelConfig = None) -> HiFT:
    """Build the network described by ``config`` (defaults: the published HiFT)."""
    return HiFT(config or ModelConfig())
