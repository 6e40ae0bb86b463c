"""Distillation from NanoTrack v3: its score and box maps on the same training pairs as extra targets.

NanoTrack v3 (the teacher) was trained for tracking on six large datasets; a HiFT head trained on
the few sequences and photos of ``../shared/data/train`` sees far fewer objects and distractors.
On every training pair the teacher runs on the same template and search crops (a 287 search crop
gives it 17 x 17 cells, of which 3..13 are HiFT's 11 x 11 grid: see :mod:`hift.models.nanotrack`),
and the student is pulled towards its outputs beside the ground-truth labels:

- ``distill_score``: soft cross-entropy of ``cls1`` against the teacher's foreground probability
  p, plus binary cross-entropy of ``cls2`` against p (both means over every cell);
- ``distill_box``: 1 - IoU between the student's decoded box and the teacher's at every cell,
  weighted by p (where the teacher sees the target, its box is worth copying).

total += score_weight x distill_score + box_weight x distill_box. The teacher is frozen (eval mode,
no gradient) and never leaves this module; checkpoints hold only the student. With ``label_gate``
the ground truth corrects the teacher before both terms (:func:`gate_by_label`).
"""

from __future__ import annotations

from typing import Dict, Mapping

import torch
import torch.nn.functional as F

from hift.models.grid import cell_positions, distances_to_boxes
from hift.training.loss import box_iou, decode_boxes, weighted_mean

DISTILL_KEYS = ("distill_score", "distill_box")


def _on_grid(logits: torch.Tensor, distances: torch.Tensor) -> Dict[str, torch.Tensor]:
    from hift.models.nanotrack import on_hift_grid

    grid = on_hift_grid(logits, distances)
    positions = torch.as_tensor(cell_positions(grid["distances"].shape[-1]), dtype=torch.float32,
                                device=distances.device)
    return {"score": grid["score"], "boxes": distances_to_boxes(grid["distances"], positions)}


def teacher_targets(teacher, template: torch.Tensor, search: torch.Tensor) -> Dict[str, torch.Tensor]:
    """The teacher's ``score`` (B, 1, 11, 11) and corner ``boxes`` (B, 4, 11, 11, search-crop pixels)
    on HiFT's grid for a batch of 127 / 287 crops (BGR 0..255)."""
    with torch.no_grad():
        return _on_grid(*teacher(template.float(), search.float()))


def teacher_targets_from_features(teacher, template_features: torch.Tensor, search_features: torch.Tensor) -> Dict[str, torch.Tensor]:
    """:func:`teacher_targets` from the teacher's trunk outputs (block 9) of both crops."""
    with torch.no_grad():
        return _on_grid(*teacher.head(template_features.float(), search_features.float()))


def gate_by_label(score: torch.Tensor, corners: torch.Tensor, negative: torch.Tensor) -> torch.Tensor:
    """The teacher's ``score`` (B, 1, g, g) kept at the cells whose position (16 j + 63) lies inside
    the pair's target box ``corners`` (B, 4: x1, y1, x2, y2 on the search crop), zero at every other
    cell and on every pair whose ``negative`` (B,) is set. The teacher's answers carry its mistakes:
    on a crop with a look-alike it may score both objects, and the labels say which one is the target."""
    positions = torch.as_tensor(cell_positions(score.shape[-1]), dtype=score.dtype, device=score.device)
    xs, ys = positions[0][None], positions[1][None]
    box = corners.to(score.device, score.dtype)[:, :, None, None]
    inside = (xs >= box[:, 0]) & (xs <= box[:, 2]) & (ys >= box[:, 1]) & (ys <= box[:, 3])
    keep = inside & (negative.to(score.device) < 0.5)[:, None, None]
    return score * keep[:, None].to(score.dtype)


def distillation_terms(outputs: Mapping[str, torch.Tensor], targets: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """``distill_score`` and ``distill_box`` of the student's ``outputs`` against ``targets``
    (:func:`teacher_targets`); see the module docstring."""
    score = targets["score"].float()
    log_probs = F.log_softmax(outputs["cls1"].float(), dim=1)
    cls1 = -(score[:, 0] * log_probs[:, 1] + (1 - score[:, 0]) * log_probs[:, 0]).mean()
    cls2 = F.binary_cross_entropy_with_logits(outputs["cls2"].float(), score)
    iou = box_iou(decode_boxes(outputs["loc"].float()), targets["boxes"].float())
    return {"distill_score": cls1 + cls2, "distill_box": weighted_mean(1.0 - iou, score[:, 0])}


class Distiller:
    """Adds the distillation terms to a batch's losses (``add_terms``), the teacher loaded from
    ``weights`` (NanoTrack v3's ``nanotrackv3_state_dict.pt``; empty: the default place)."""

    def __init__(self, weights: str, score_weight: float, box_weight: float, device: torch.device,
                 label_gate: bool = False):
        from hift.models.backbones.mobilenetv3 import read_nanotrack_v3_state
        from hift.models.nanotrack import nanotrack_v3_from_state

        self.teacher = nanotrack_v3_from_state(read_nanotrack_v3_state(weights or None), where=weights or "teacher")
        self.teacher.to(device).requires_grad_(False)
        self.score_weight = score_weight
        self.box_weight = box_weight
        self.label_gate = label_gate

    def shares_trunk(self, trunk: torch.nn.Module) -> bool:
        """True when ``trunk`` holds the teacher's own trunk weights (then the teacher's maps can be
        computed from the student's trunk outputs)."""
        mine, theirs = self.teacher.backbone.features.state_dict(), trunk.features.state_dict()
        return mine.keys() == theirs.keys() and all(torch.equal(mine[k].cpu(), theirs[k].cpu()) for k in mine)

    def targets(self, batch: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """The teacher's maps for ``batch``: stored ones (``teacher_score``, ``teacher_boxes``, from a
        feature cache) or computed from its crops."""
        if "teacher_score" in batch:
            targets = {"score": batch["teacher_score"], "boxes": batch["teacher_boxes"]}
        else:
            targets = teacher_targets(self.teacher, batch["template"], batch["search"])
        if self.label_gate:
            targets["score"] = gate_by_label(targets["score"].float(), batch["bbox"], batch["negative"])
        return targets

    def add_terms(self, losses: Dict[str, torch.Tensor], outputs: Mapping[str, torch.Tensor],
                  batch: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        terms = distillation_terms(outputs, self.targets(batch))
        losses = dict(losses)
        losses.update(terms)
        losses["total"] = losses["total"] + self.score_weight * terms["distill_score"] + self.box_weight * terms["distill_box"]
        return losses
