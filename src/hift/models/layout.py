"""Parameter names of the released HiFT checkpoints (``backbone.layerK.*``, ``grader.*``) and ours.

Pure functions on state dicts (no file I/O). ``released_to_ours`` and ``ours_to_released`` are
inverse renamings; a key that no rule covers is returned unchanged, so the strict loader reports
it as unexpected.
"""

from __future__ import annotations

import re
from typing import Dict, List, Mapping, Tuple

# (released prefix pattern, our prefix); "{n}" stands for a layer index.
_RULES: List[Tuple[str, str]] = [
    ("backbone.", "backbone."),
    ("grader.conv1.", "downsample_high."),
    ("grader.conv3.", "downsample_middle."),
    ("grader.conv2.", "downsample_low."),
    ("grader.convloc.9.", "head.box_output."),
    ("grader.convloc.", "head.regression_tower."),
    ("grader.convcls.", "head.classification_tower."),
    ("grader.cls1.", "head.cls1_output."),
    ("grader.cls2.", "head.cls2_output."),
    ("grader.row_embed.", "position.row."),
    ("grader.col_embed.", "position.column."),
    ("grader.transformer.encoder.layers.{n}.self_attn.", "transformer.encoder_layers.{n}.self_attn."),
    ("grader.transformer.encoder.layers.{n}.cross_attn.conv1.0.", "transformer.encoder_layers.{n}.modulation.transpose_conv."),
    ("grader.transformer.encoder.layers.{n}.cross_attn.linear1.", "transformer.encoder_layers.{n}.modulation.fc1."),
    ("grader.transformer.encoder.layers.{n}.cross_attn.linear2.", "transformer.encoder_layers.{n}.modulation.fc2."),
    ("grader.transformer.encoder.layers.{n}.cross_attn.gamma", "transformer.encoder_layers.{n}.modulation.gamma"),
    ("grader.transformer.encoder.layers.{n}.eles.", "transformer.encoder_layers.{n}.unused_local_conv."),
    ("grader.transformer.encoder.layers.{n}.linear1.", "transformer.encoder_layers.{n}.feed_forward.linear1."),
    ("grader.transformer.encoder.layers.{n}.linear2.", "transformer.encoder_layers.{n}.feed_forward.linear2."),
    ("grader.transformer.encoder.layers.{n}.norm0.", "transformer.encoder_layers.{n}.norm_query."),
    ("grader.transformer.encoder.layers.{n}.norm1.", "transformer.encoder_layers.{n}.norm_attention."),
    ("grader.transformer.encoder.layers.{n}.norm2.", "transformer.encoder_layers.{n}.norm_output."),
    ("grader.transformer.encoder.norm.", "transformer.encoder_norm."),
    ("grader.transformer.decoder.layers.{n}.self_attn.", "transformer.decoder_layers.{n}.self_attn."),
    ("grader.transformer.decoder.layers.{n}.multihead_attn.", "transformer.decoder_layers.{n}.cross_attn."),
    ("grader.transformer.decoder.layers.{n}.linear1.", "transformer.decoder_layers.{n}.feed_forward.linear1."),
    ("grader.transformer.decoder.layers.{n}.linear2.", "transformer.decoder_layers.{n}.feed_forward.linear2."),
    ("grader.transformer.decoder.layers.{n}.norm1.", "transformer.decoder_layers.{n}.norm_self."),
    ("grader.transformer.decoder.layers.{n}.norm2.", "transformer.decoder_layers.{n}.norm_cross."),
    ("grader.transformer.decoder.layers.{n}.norm3.", "transformer.decoder_layers.{n}.norm_output."),
    ("grader.transformer.decoder.norm.", "transformer.decoder_norm."),
]


def _compile(pattern: str) -> re.Pattern:
    return re.compile("^" + re.escape(pattern).replace(re.escape("{n}"), r"(\d+)"))


_FORWARD = [(_compile(a), b) for a, b in _RULES]
_BACKWARD = [(_compile(b), a) for a, b in _RULES]


def _rename(key: str, rules) -> str:
    for pattern, replacement in rules:
        match = pattern.match(key)
        if match:
            prefix = replacement.replace("{n}", match.group(1)) if match.groups() else replacement
            return prefix + key[match.end():]
    return key


def strip_module_prefix(state: Mapping[str, object]) -> Dict[str, object]:
    """Drop the ``module.`` prefix that (Distributed)DataParallel adds, when every key has it."""
    if state and all(k.startswith("module.") for k in state):
        return {k[len("module."):]: v for k, v in state.items()}
    return dict(state)


def is_released_layout(state: Mapping[str, object]) -> bool:
    """True when the keys look like the published code's (``grader.*`` present)."""
    return any(k.startswith("grader.") for k in state)


def released_to_ours(state: Mapping[str, object]) -> Dict[str, object]:
    """Rename a released state dict (``backbone.*``, ``grader.*``) to hift's parameter names."""
    return {_rename(k, _FORWARD): v for k, v in state.items()}


def ours_to_released(state: Mapping[str, object]) -> Dict[str, object]:
    """Rename hift's parameter names to the released layout (for tools that expect it)."""
    return {_rename(k, _BACKWARD): v for k, v in state.items()}


def released_name(our_key: str) -> str:
    """The released name of one of our keys (for error messages about released files)."""
    return _rename(our_key, _BACKWARD)
