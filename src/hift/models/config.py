"""Architecture configuration of a HiFT network (typed; stored in every checkpoint hift writes)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class ModelConfig:
    """What network to build. The defaults are the published HiFT (AlexNet-BN, ICCV 2021).

    ``modulation_layout`` selects how the encoder turns the (cells, batch, channels) sequences
    into maps for the modulation layer: ``"published"`` reproduces the released code's plain
    reshape (channels and cells scrambled by a fixed permutation; samples of a batch mix when
    batch > 1), which the released checkpoints depend on; ``"fixed"`` moves the axes properly
    and keeps samples independent, which is what new training runs should use.
    """

    backbone: Literal["alexnet", "efficientnet_lite0", "nanotrack_v3_mobilenet"] = "alexnet"
    backbone_pretrained: bool = False
    # Pretrained file of a backbone that takes one from a path (nanotrack_v3_mobilenet:
    # nanotrackv3_state_dict.pt; empty = $HIFT_NANOTRACK_V3_DIR).
    backbone_weights: str = ""
    # Width of the backbone's adjust neck (0 = the backbone's default; alexnet has none).
    backbone_adjust_channels: int = 0
    d_model: int = 192
    num_heads: int = 6
    num_encoder_layers: int = 1
    num_decoder_layers: int = 2
    feedforward_dim: int = 2048
    dropout: float = 0.1
    modulation_hidden: int = 32
    head_groups: int = 32  # GroupNorm groups of the head towers (which have d_model channels)
    position_table_size: int = 50
    modulation_layout: Literal["published", "fixed"] = "published"
    # Ablation variants of the paper's Table (see hift.models.hift for what each changes).
    variant: Literal["hift", "baseline", "ot", "ft", "hft_pe", "hft_rl"] = "hift"
    # Not in the published network (False): add to the low-resolution level's depth-wise
    # correlation a point-wise one (hift.models.correlation.PointwiseCorrelation), as the
    # NanoTrack teacher's head has; it starts at zero, so a checkpoint without it fine-tunes from
    # its own outputs.
    pointwise_correlation: bool = False
    # Where that branch joins: "correlation" adds its maps (1x1 convolution to the level's
    # channels, starting at zero) to the depth-wise correlation map before the downsample, whose
    # values are tens of times larger, so the branch learns slowly; "features" adds them to the
    # downsampled low-resolution map (d_model channels, after BN and ReLU) through a 1x1
    # convolution and a BN whose scale starts at zero: the same zero start, at the scale of
    # the map it joins.
    pointwise_join: Literal["correlation", "features"] = "correlation"

    def __post_init__(self):
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model {self.d_model} is not divisible by num_heads {self.num_heads}")
        if self.d_model % 2:
            raise ValueError("d_model must be even (half column, half row position embedding)")
        if self.head_groups < 1 or self.d_model % self.head_groups:
            raise ValueError(f"d_model {self.d_model} is not divisible by head_groups {self.head_groups} "
                             "(the GroupNorm groups of the head towers)")
