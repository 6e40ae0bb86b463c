"""The hierarchical feature transformer of HiFT.

Sequences are (cells, batch, channels), cells = 11 * 11 = 121, as in the published code.

Encoder layer (inputs A = high-resolution map + PE, B = middle-resolution map + PE):
attention with query = key = Norm0(A + B), value = A; A' = Norm1(A + attention); the modulation
layer on (A', B); then Norm2(M + FFN(M)). The decoder is a standard post-norm decoder whose target
is the low-resolution map and whose memory is the encoder output.

Attention weights are never used: in eval mode the attention layers skip computing them (the
fused scaled-dot-product kernel); in training they take the explicit path, whose dropout draws
are the published code's.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import nn
from torch.nn import functional as F


class Modulation(nn.Module):
    """The modulation layer: A' + gamma * T(concat(A', B)) * FC2(ReLU(FC1(GAP(B)))) * A'.

    T is a 1x1 transposed convolution (2C -> C, with bias), FC1/FC2 1x1 convolutions without bias,
    dropout between them in training, no sigmoid after FC2; ``gamma`` is one learned scalar
    (zero-initialised, so a fresh layer starts as the identity).
    """

    def __init__(self, channels: int, hidden: int, dropout: float = 0.5):
        super().__init__()
        self.transpose_conv = nn.ConvTranspose2d(2 * channels, channels, kernel_size=1, stride=1)
        self.fc1 = nn.Conv2d(channels, hidden, 1, bias=False)
        self.fc2 = nn.Conv2d(hidden, channels, 1, bias=False)
        self.dropout = nn.Dropout(dropout)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, attended: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        channel_weight = self.fc2(self.dropout(F.relu(self.fc1(F.adaptive_avg_pool2d(other, 1)))))
        weight = self.transpose_conv(torch.cat((attended, other), 1)) * channel_weight
        return attended + self.gamma * weight * attended


class FeedForward(nn.Module):
    def __init__(self, d_model: int, hidden: int, dropout: float):
        super().__init__()
        self.linear1 = nn.Linear(d_model, hidden)
        self.linear2 = nn.Linear(hidden, d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear2(self.dropout(F.relu(self.linear1(x))))


def sequence_to_map(sequence: torch.Tensor, height: int, width: int, layout: str) -> torch.Tensor:
    """(cells, batch, C) -> (batch, C, H, W).

    ``layout="published"`` is the released code's plain reshape of the memory without moving the
    axes first (a fixed scrambling of channels and cells, mixing samples when batch > 1), which
    released checkpoints were trained with; ``"fixed"`` is the proper permutation.
    """
    cells, batch, channels = sequence.shape
    if layout == "published":
        return sequence.contiguous().reshape(batch, channels, height, width)
    return sequence.permute(1, 2, 0).reshape(batch, channels, height, width)


def map_to_sequence(feature_map: torch.Tensor) -> torch.Tensor:
    """(batch, C, H, W) -> (cells, batch, C), cells row by row."""
    batch, channels = feature_map.shape[:2]
    return feature_map.reshape(batch, channels, -1).permute(2, 0, 1)


class EncoderLayer(nn.Module):
    """HiFT's encoder layer; ``use_modulation=False`` gives the +FT ablation (no modulation layer)."""

    def __init__(self, d_model, num_heads, feedforward_dim, dropout, modulation_hidden,
                 layout="published", use_modulation=True):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout)
        self.modulation = Modulation(d_model, modulation_hidden) if use_modulation else None
        # In the released checkpoints but never used in the forward pass; kept so that a
        # released file loads (and saves back) key for key. Its 32 groups (the released ones)
        # leave no trace in the weights, so a width that 32 does not divide takes fewer.
        self.unused_local_conv = nn.Sequential(nn.Conv2d(d_model, d_model, 3, padding=1),
                                               nn.GroupNorm(math.gcd(32, d_model), d_model))
        self.feed_forward = FeedForward(d_model, feedforward_dim, dropout)
        self.norm_query = nn.LayerNorm(d_model)
        self.norm_attention = nn.LayerNorm(d_model)
        self.norm_output = nn.LayerNorm(d_model)
        self.dropout_attention = nn.Dropout(dropout)
        self.dropout_output = nn.Dropout(dropout)
        self.layout = layout

    def forward(self, high: torch.Tensor, middle: torch.Tensor) -> torch.Tensor:
        query = self.norm_query(high + middle)
        attended = self.self_attn(query, query, high, need_weights=self.training)[0]
        attended = self.norm_attention(high + self.dropout_attention(attended))
        if self.modulation is not None:
            side = math.isqrt(attended.shape[0])
            modulated = self.modulation(
                sequence_to_map(attended, side, side, self.layout),
                sequence_to_map(middle, side, side, self.layout),
            )
            attended = map_to_sequence(modulated)
        return self.norm_output(attended + self.dropout_output(self.feed_forward(attended)))


class DecoderLayer(nn.Module):
    """Standard post-norm transformer decoder layer (self-attention, cross-attention, FFN)."""

    def __init__(self, d_model, num_heads, feedforward_dim, dropout):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout)
        self.cross_attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout)
        self.feed_forward = FeedForward(d_model, feedforward_dim, dropout)
        self.norm_self = nn.LayerNorm(d_model)
        self.norm_cross = nn.LayerNorm(d_model)
        self.norm_output = nn.LayerNorm(d_model)
        self.dropout_self = nn.Dropout(dropout)
        self.dropout_cross = nn.Dropout(dropout)
        self.dropout_output = nn.Dropout(dropout)

    def forward(self, target: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        attended = self.self_attn(target, target, target, need_weights=self.training)[0]
        target = self.norm_self(target + self.dropout_self(attended))
        attended = self.cross_attn(target, memory, memory, need_weights=self.training)[0]
        target = self.norm_cross(target + self.dropout_cross(attended))
        return self.norm_output(target + self.dropout_output(self.feed_forward(target)))


class StandardEncoderLayer(nn.Module):
    """Plain post-norm self-attention encoder layer (for the +OT ablation)."""

    def __init__(self, d_model, num_heads, feedforward_dim, dropout):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout)
        self.feed_forward = FeedForward(d_model, feedforward_dim, dropout)
        self.norm_attention = nn.LayerNorm(d_model)
        self.norm_output = nn.LayerNorm(d_model)
        self.dropout_attention = nn.Dropout(dropout)
        self.dropout_output = nn.Dropout(dropout)

    def forward(self, source: torch.Tensor, position: Optional[torch.Tensor] = None) -> torch.Tensor:
        query = source if position is None else source + position
        attended = self.self_attn(query, query, source, need_weights=self.training)[0]
        source = self.norm_attention(source + self.dropout_attention(attended))
        return self.norm_output(source + self.dropout_output(self.feed_forward(source)))


def _decoder_stack(d_model, num_heads, feedforward_dim, dropout, count) -> nn.ModuleList:
    return nn.ModuleList(DecoderLayer(d_model, num_heads, feedforward_dim, dropout) for _ in range(count))


def _decode(layers: nn.ModuleList, norm: nn.LayerNorm, target: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
    for layer in layers:
        target = layer(target, memory)
    return norm(target)


def _xavier_init(module: nn.Module) -> None:
    # as the published Transformer._reset_parameters: every matrix-shaped parameter
    for parameter in module.parameters():
        if parameter.dim() > 1:
            nn.init.xavier_uniform_(parameter)


class HierarchicalFeatureTransformer(nn.Module):
    """Encoder on the two high-resolution maps, decoder on the low-resolution map."""

    def __init__(self, d_model=192, num_heads=6, num_encoder_layers=1, num_decoder_layers=2,
                 feedforward_dim=2048, dropout=0.1, modulation_hidden=32, layout="published",
                 use_modulation=True):
        super().__init__()
        self.encoder_layers = nn.ModuleList(
            EncoderLayer(d_model, num_heads, feedforward_dim, dropout, modulation_hidden, layout, use_modulation)
            for _ in range(num_encoder_layers)
        )
        self.encoder_norm = nn.LayerNorm(d_model)
        self.decoder_layers = _decoder_stack(d_model, num_heads, feedforward_dim, dropout, num_decoder_layers)
        self.decoder_norm = nn.LayerNorm(d_model)
        _xavier_init(self)

    def forward(self, high: torch.Tensor, middle: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
        memory = high
        for layer in self.encoder_layers:
            memory = layer(memory, middle)
        return _decode(self.decoder_layers, self.decoder_norm, low, self.encoder_norm(memory))


class ObjectQueryTransformer(nn.Module):
    """The +OT ablation: a standard DETR-style transformer with learned object queries.

    The encoder runs over the sum of the three levels (with position encoding); one learned query
    per output cell is decoded against it, so the heads still see an 11 x 11 map.
    """

    def __init__(self, d_model=192, num_heads=6, num_encoder_layers=1, num_decoder_layers=2,
                 feedforward_dim=2048, dropout=0.1, num_queries=121):
        super().__init__()
        self.encoder_layers = nn.ModuleList(
            StandardEncoderLayer(d_model, num_heads, feedforward_dim, dropout) for _ in range(num_encoder_layers)
        )
        self.encoder_norm = nn.LayerNorm(d_model)
        self.queries = nn.Embedding(num_queries, d_model)
        self.decoder_layers = _decoder_stack(d_model, num_heads, feedforward_dim, dropout, num_decoder_layers)
        self.decoder_norm = nn.LayerNorm(d_model)
        _xavier_init(self)

    def forward(self, source: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        memory = source
        for layer in self.encoder_layers:
            memory = layer(memory, position)
        queries = self.queries.weight[:, None, :].expand(-1, source.shape[1], -1)
        return _decode(self.decoder_layers, self.decoder_norm, queries, self.encoder_norm(memory))
