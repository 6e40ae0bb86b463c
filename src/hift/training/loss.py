"""The published HiFT training loss, as small pure functions on batched tensors.

Targets come from :mod:`hift.data.labels` (see ``shared/reference/README.md``, "Training targets"):

- ``cls1`` (B, 2, H, W) logits against ``cls1_label`` (B, 1, H, W) coded 1 positive, 0 negative,
  -1 unused, -2 ignored: 0.5 * NLL(positives) + 0.5 * NLL(negatives) on log-softmax, each a mean
  over the selected cells of the whole batch (``cls1_pooling="batch"``, published) or per sample
  and then over the samples that have such cells (``"sample"``). A term with no cells is 0; the
  published code also drops the positive term when the batch holds exactly one positive cell
  (``cls1_single_positive="dropped"``: its ``nonzero().squeeze()`` turns one index into a 0-d
  tensor, which its emptiness test takes for "no cell");
- ``cls2`` (B, 1, H, W) logit against the circular label (B, 1, H, W): binary cross-entropy with
  logits, mean over every cell;
- ``loc`` (B, 4, H, W) tanh-encoded (left, right, top, bottom) against ``loc_target``: both decoded
  to corner boxes (codes beyond +-0.99 handled as ``loc_decode`` says, atanh, x 143, from the cell
  positions 16 j + 63), then the ``loc_weight``-weighted mean of 1 - IoU (0 when every weight is 0,
  e.g. a batch of negatives). ``loc_decode="replace"`` is the published training decode: a code
  <= -1 becomes -0.99 and one >= 1 becomes 0.99 (those get no gradient), codes in (0.99, 1) stay
  as they are; ``"clip"`` clamps to [-0.99, 0.99] as the tracker decodes;
- total: 2.4 * IoU loss + 1.0 * (cls1 + cls2).

Precision follows the tensors given, never a fixed type: every term is computed in at least
float32 (a float16 AMP output is promoted) and in the precision of the network's outputs, so a
float64 model gives a float64 loss end to end. As in the published code, the BCE and the weighted
IoU mean also take the labels' precision (float64 labels, the published dataset's, make them
float64 for a float32 model), while cls1 and the box decoding stay in the outputs' precision
(float32 for a float32 model, as the published decoder's float32 grid makes them).

IoU as in the released code: the intersection width and height are clamped at 0, areas are
(x2 - x1)(y2 - y1) of the decoded corners, IoU = intersection / (union + 1e-6) clamped at 0, plus
1e-6, and the
weighted mean divides by (sum of weights + 1e-6). A predicted box whose decoded corners are
inverted (left + right < 0, i.e. x2 < x1) has IoU 0 and no gradient, as in the released code.

``box_loss="giou"`` (:func:`giou_loss`) is the other formulation found in the released
repository's history: the predicted corners are sorted first (so an inverted box counts as the
box it spans) and the loss is 1 - GIoU, which also gives a gradient to boxes that miss the target.
It is an option for runs from a randomly initialised backbone, where most initial boxes are
inverted; the default is the IoU loss of the reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Mapping

import torch
import torch.nn.functional as F

from hift.models.grid import LOC_SCALE, TANH_CLIP, cell_positions, decode_distances, distances_to_boxes

CLS_WEIGHT = 1.0
LOC_WEIGHT = 2.4
POSITIVE, NEGATIVE = 1, 0


@dataclass
class LossWeights:
    """Weights of the total loss (published: classification 1.0, IoU 2.4)."""

    cls: float = CLS_WEIGHT
    loc: float = LOC_WEIGHT


@dataclass
class LossSemantics:
    """How the published loss treats its corner cases (see the module docstring); the defaults
    are the published code's."""

    cls1_pooling: str = "batch"            # "batch" | "sample"
    cls1_single_positive: str = "dropped"  # "dropped" | "kept"
    loc_decode: str = "replace"            # "replace" | "clip"


PUBLISHED_SEMANTICS = LossSemantics()


def select_nll(log_probs: torch.Tensor, label: torch.Tensor, code: int, drop_single: bool = False) -> torch.Tensor:
    """Mean negative log-likelihood of class ``code`` over the cells whose label equals ``code``.

    ``log_probs`` (B, 2, H, W) log-softmax over the two classes, ``label`` (B, 1, H, W). Returns 0
    (keeping the graph) when no cell has that label, and also when exactly one has and
    ``drop_single``.
    """
    mask = label[:, 0] == code
    picked = log_probs[:, code][mask]
    if picked.numel() == 0 or drop_single and picked.numel() == 1:
        return log_probs.sum() * 0.0
    return -picked.mean()


def at_least_float32(values: torch.Tensor) -> torch.Tensor:
    """``values`` in float32 when of lower precision (float16 under AMP), else unchanged (float64 stays)."""
    return values.to(torch.promote_types(values.dtype, torch.float32))


def cls1_loss(cls1: torch.Tensor, cls1_label: torch.Tensor, semantics: LossSemantics = PUBLISHED_SEMANTICS) -> torch.Tensor:
    """0.5 * NLL(positives) + 0.5 * NLL(negatives) of the two-class logits ``cls1`` (B, 2, H, W),
    in the logits' precision (at least float32)."""
    log_probs = F.log_softmax(at_least_float32(cls1), dim=1)
    drop = semantics.cls1_single_positive == "dropped"
    if semantics.cls1_pooling == "batch":
        return 0.5 * select_nll(log_probs, cls1_label, POSITIVE, drop) + 0.5 * select_nll(log_probs, cls1_label, NEGATIVE)
    terms = []
    for code, drop_single in ((POSITIVE, drop), (NEGATIVE, False)):
        means = [select_nll(log_probs[b:b + 1], cls1_label[b:b + 1], code, drop_single)
                 for b in range(cls1.shape[0]) if (cls1_label[b, 0] == code).sum() > (1 if drop_single else 0)]
        terms.append(torch.stack(means).mean() if means else log_probs.sum() * 0.0)
    return 0.5 * terms[0] + 0.5 * terms[1]


def _promoted(values: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """``values`` in at least float32 and at least ``other``'s precision (float64 labels -> float64)."""
    values = at_least_float32(values)
    return values.to(torch.promote_types(values.dtype, other.dtype))


def cls2_loss(cls2: torch.Tensor, cls2_target: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy with logits of ``cls2`` (B, 1, H, W) against the circular label, mean over cells."""
    logits = _promoted(cls2, cls2_target)
    return F.binary_cross_entropy_with_logits(logits, cls2_target.to(logits.dtype))


def replace_saturated_codes(loc: torch.Tensor) -> torch.Tensor:
    """The published training decode's guard: codes <= -1 -> -0.99, >= 1 -> 0.99, others kept."""
    saturated = TANH_CLIP * torch.ones_like(loc)
    return torch.where(loc >= 1, saturated, torch.where(loc <= -1, -saturated, loc))


def decode_boxes(loc: torch.Tensor, loc_decode: str = "clip") -> torch.Tensor:
    """tanh-encoded (left, right, top, bottom) maps (B, 4, H, W) -> corner boxes (B, 4, H, W) in
    search-crop pixels (x1, y1, x2, y2), from the cells at 16 j + 63, 16 i + 63. ``loc_decode``:
    ``clip`` clamps the codes to +-0.99 (the tracker's decoding), ``replace`` is the published
    training decode (:func:`replace_saturated_codes`); a code so changed gets no gradient.
    """
    positions = torch.as_tensor(cell_positions(loc.shape[-1]), dtype=loc.dtype, device=loc.device)
    if loc_decode == "replace":
        return distances_to_boxes(replace_saturated_codes(loc).atanh() * LOC_SCALE, positions)
    return distances_to_boxes(decode_distances(loc), positions)


def box_iou(boxes_a: torch.Tensor, boxes_b: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """IoU of corner boxes with the 4 coordinates on axis 1 ((B, 4, H, W) -> (B, H, W)).

    Released-code arithmetic: overlaps clamped at 0, areas (x2 - x1)(y2 - y1) taken as they are,
    intersection / (union + eps), clamped at 0, plus eps (so the IoU loss of a perfect box is
    -eps and that of an inverted one 1 - eps, as published).
    """
    ax1, ay1, ax2, ay2 = boxes_a.unbind(1)
    bx1, by1, bx2, by2 = boxes_b.unbind(1)
    inter_w = (torch.minimum(ax2, bx2) - torch.maximum(ax1, bx1)).clamp(min=0)
    inter_h = (torch.minimum(ay2, by2) - torch.maximum(ay1, by1)).clamp(min=0)
    intersection = inter_w * inter_h
    union = (ax2 - ax1) * (ay2 - ay1) + (bx2 - bx1) * (by2 - by1) - intersection
    return (intersection / (union + eps)).clamp(min=0) + eps


def sort_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(x1, y1, x2, y2) on axis 1 with x1 <= x2 and y1 <= y2 (an inverted box -> the box it spans)."""
    x1, y1, x2, y2 = boxes.unbind(1)
    return torch.stack([torch.minimum(x1, x2), torch.minimum(y1, y2), torch.maximum(x1, x2), torch.maximum(y1, y2)], 1)


def box_giou(boxes_a: torch.Tensor, boxes_b: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Generalised IoU of proper corner boxes (axis 1): IoU - (C - U) / C, C the enclosing box area."""
    ax1, ay1, ax2, ay2 = boxes_a.unbind(1)
    bx1, by1, bx2, by2 = boxes_b.unbind(1)
    inter_w = (torch.minimum(ax2, bx2) - torch.maximum(ax1, bx1)).clamp(min=0)
    inter_h = (torch.minimum(ay2, by2) - torch.maximum(ay1, by1)).clamp(min=0)
    intersection = inter_w * inter_h
    union = (ax2 - ax1) * (ay2 - ay1) + (bx2 - bx1) * (by2 - by1) - intersection + eps
    enclosing = (torch.maximum(ax2, bx2) - torch.minimum(ax1, bx1)) * (torch.maximum(ay2, by2) - torch.minimum(ay1, by1)) + eps
    return intersection / union - (enclosing - union) / enclosing


def weighted_mean(values: torch.Tensor, weight: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """sum(values * weight) / (sum(weight) + eps); when every weight is 0, the (zero) sum itself,
    which keeps the graph (released code)."""
    values = _promoted(values, weight)
    weight = weight.to(values.dtype)
    total = weight.sum()
    weighted = (values * weight).sum()
    if total <= 0:
        return weighted
    return weighted / (total + eps)


def decode_pair(loc: torch.Tensor, loc_target: torch.Tensor, loc_decode: str):
    """The predicted and the target boxes, both decoded in the prediction's precision (at least
    float32): (predicted, target) corner boxes (B, 4, H, W)."""
    loc = at_least_float32(loc)
    return decode_boxes(loc, loc_decode), decode_boxes(loc_target.to(loc.dtype), loc_decode)


def iou_loss(loc: torch.Tensor, loc_target: torch.Tensor, loc_weight: torch.Tensor, loc_decode: str = "clip") -> torch.Tensor:
    """Weighted mean of 1 - IoU between the decoded prediction and the decoded target boxes.

    ``loc``/``loc_target`` (B, 4, H, W) tanh-encoded, ``loc_weight`` (B, 1, H, W).
    """
    iou = box_iou(*decode_pair(loc, loc_target, loc_decode))
    return weighted_mean(1.0 - iou, loc_weight[:, 0])


def giou_loss(loc: torch.Tensor, loc_target: torch.Tensor, loc_weight: torch.Tensor, loc_decode: str = "clip") -> torch.Tensor:
    """Weighted mean of 1 - GIoU, predicted corners sorted first (see the module docstring)."""
    predicted, target = decode_pair(loc, loc_target, loc_decode)
    giou = box_giou(sort_corners(predicted), target)
    return weighted_mean(1.0 - giou, loc_weight[:, 0])


BOX_LOSSES = {"iou": iou_loss, "giou": giou_loss}


def hift_loss(outputs: Mapping[str, torch.Tensor], batch: Mapping[str, torch.Tensor],
              weights: LossWeights = LossWeights(), box_loss: str = "iou",
              semantics: LossSemantics = PUBLISHED_SEMANTICS) -> Dict[str, torch.Tensor]:
    """All loss terms of one batch: ``cls1``, ``cls2``, ``iou`` (the box term, 1 - IoU or 1 - GIoU)
    and ``total`` = loc * iou + cls * (cls1 + cls2)."""
    terms = {
        "cls1": cls1_loss(outputs["cls1"], batch["cls1_label"], semantics),
        "cls2": cls2_loss(outputs["cls2"], batch["cls2_target"]),
        "iou": BOX_LOSSES[box_loss](outputs["loc"], batch["loc_target"], batch["loc_weight"], semantics.loc_decode),
    }
    terms["total"] = weights.loc * terms["iou"] + weights.cls * (terms["cls1"] + terms["cls2"])
    return terms
