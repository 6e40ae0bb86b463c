"""OPE scores in pytracking's convention (``pytracking/analysis/extract_results.py``).

The rules of pytracking's analysis (visionml/pytracking, ``calc_seq_err_robust``,
``calc_iou_overlap``, ``calc_err_center``, ``extract_results``, ``plot_results.get_auc_curve`` and
``get_prec_curve``), implemented afresh for one sequence at a time:

1. a result with a NaN value or a negative width or height is refused (pytracking stops there);
2. a prediction with zero width or height on a frame whose ground truth has no NaN takes the
   previous prediction (frame 0 excluded; carried forward in frame order);
3. a result longer than the ground truth is cut, a shorter one is padded with ``0,0,0,0`` rows
   (under the ``lasot`` rule a shorter one is refused);
4. the prediction of frame 0 is replaced by the ground truth of frame 0;
5. a frame is valid when all four ground-truth values are > 0 (and, under ``lasot``, the target
   is visible);
6. IoU is the continuous overlap of ``[x, x+w) x [y, y+h)``, centres are ``x + (w - 1) / 2``;
   an invalid frame gets IoU -1 (fails every threshold), normalized centre error -1 (a hit) and
   centre error -1 (a hit) under ``uav``, +inf (a miss) under every other rule; under ``lasot``
   a frame with the target not visible gets +inf for both centre errors;
7. success(t) = #(IoU > t) / L for t = 0, 0.05, ..., 1; precision(d) = #(error <= d) / L for
   d = 0..50 px; normalized precision the same for 0, 0.01, ..., 0.5; L is every ground-truth
   frame, or with ``exclude_invalid`` the valid ones only (numerators unchanged);
8. sequences weigh equally in the mean (``mean_scores`` of :mod:`conventions`).

Which rule a dataset gets follows pytracking's dataset loaders: ``uav`` for the UAV123 family,
``lasot`` for LaSOT, the default branch (``otb``, ``nfs``, ``got10k``, ...) for every other. On the
default branch pytracking stops at a ground truth holding NaN; hift scores such a sequence as that
branch does without the check and says so in a warning.
"""

from __future__ import annotations

import warnings
from typing import Optional

import numpy as np

from hift.errors import InputError
from hift.evaluation.scores import SequenceScores
from hift.evaluation.results import ResultWarning

#: pytracking's overlap thresholds, ``torch.arange(0.0, 1.05, 0.05, dtype=torch.float64)`` as torch
#: computes them: i * 0.05 except 0.65 and 0.75, one unit in the last place higher (an IoU of exactly
#: 0.65 fails t = 0.65 there, as in pytracking).
SUCCESS_THRESHOLDS = np.arange(21) * 0.05
SUCCESS_THRESHOLDS[[13, 15]] = np.nextafter(SUCCESS_THRESHOLDS[[13, 15]], 1.0)
#: Centre thresholds 0..50 px.
PRECISION_THRESHOLDS = np.arange(51, dtype=np.float64)
#: Normalized centre thresholds ``arange(0, 51) / 100``.
NORM_PRECISION_THRESHOLDS = np.arange(51) / 100.0

RULES = ("uav", "lasot", "default")

#: hift dataset names whose pytracking loader sets ``Sequence.dataset = 'uav'``.
UAV_RULE_DATASETS = ("UAV123", "UAV123_10fps", "UAV20L")


def rule_for(dataset: str) -> str:
    """pytracking's rule for a hift dataset name: ``uav``, ``lasot`` or ``default``."""
    if dataset in UAV_RULE_DATASETS:
        return "uav"
    if dataset == "LaSOT":
        return "lasot"
    return "default"


def check_result(result: np.ndarray, source: str = "result") -> None:
    """pytracking's ``'Error: Invalid results'``: NaN values or a negative size anywhere in the file."""
    if np.isnan(result).any():
        raise InputError(f"{source}: NaN in the result; pytracking's convention refuses such results")
    if (result[:, 2:4] < 0).any():
        row = int(np.flatnonzero((result[:, 2:4] < 0).any(axis=1))[0]) + 1
        raise InputError(f"{source}:{row}: negative width or height; pytracking's convention refuses such results")


def carry_zero_size_forward(result: np.ndarray, ground_truth: np.ndarray) -> np.ndarray:
    """Frames 1.. whose prediction has w or h == 0 take the previous (possibly carried) prediction,
    unless their ground truth holds a NaN (pytracking's ``calc_seq_err_robust``)."""
    result = result.copy()
    gt_has_nan = np.isnan(ground_truth).any(axis=1)
    for i in range(1, min(len(result), len(ground_truth))):
        if (result[i, 2] == 0 or result[i, 3] == 0) and not gt_has_nan[i]:
            result[i] = result[i - 1]
    return result


def fit_length(result: np.ndarray, n_frames: int, rule: str, source: str = "result") -> np.ndarray:
    """Cut a longer result to ``n_frames``; pad a shorter one with ``0,0,0,0`` rows (refused under ``lasot``)."""
    if len(result) >= n_frames:
        return result[:n_frames]
    if rule == "lasot":
        raise InputError(f"{source}: {len(result)} boxes for {n_frames} frames; pytracking's LaSOT rule "
                         "refuses a shorter result")
    warnings.warn(ResultWarning(f"{source}: {len(result)} boxes for {n_frames} ground-truth frames; "
                                "the missing ones scored as 0,0,0,0 boxes (pytracking's rule)"))
    return np.vstack([result, np.zeros((n_frames - len(result), 4))])


def iou_continuous(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """pytracking's ``calc_iou_overlap``: intersection over union of ``[x, x+w) x [y, y+h)``, not clipped."""
    top_left = np.maximum(pred[:, :2], gt[:, :2])
    bottom_right = np.minimum(pred[:, :2] + pred[:, 2:] - 1.0, gt[:, :2] + gt[:, 2:] - 1.0)
    size = np.clip(bottom_right - top_left + 1.0, 0, None)
    intersection = size[:, 0] * size[:, 1]
    union = pred[:, 2] * pred[:, 3] + gt[:, 2] * gt[:, 3] - intersection
    return intersection / union


def centres(boxes: np.ndarray) -> np.ndarray:
    """``(x + 0.5 (w - 1), y + 0.5 (h - 1))`` as in pytracking's ``calc_err_center``."""
    return boxes[:, :2] + 0.5 * (boxes[:, 2:] - 1.0)


def frame_errors(pred: np.ndarray, gt: np.ndarray, rule: str, visible: Optional[np.ndarray]):
    """(IoU, centre error, normalized centre error, valid) per frame after pytracking's substitutions."""
    with np.errstate(invalid="ignore", divide="ignore"):
        valid = np.all(gt > 0, axis=1)
        if rule == "lasot" and visible is not None:
            valid &= visible
        iou = iou_continuous(pred, gt)
        centre_error = np.linalg.norm(centres(pred) - centres(gt), axis=1)
        norm_error = np.linalg.norm(centres(pred) / gt[:, 2:] - centres(gt) / gt[:, 2:], axis=1)
    iou[~valid] = -1.0
    centre_error[~valid] = -1.0 if rule == "uav" else np.inf
    norm_error[~valid] = -1.0
    if rule == "lasot" and visible is not None:
        centre_error[~visible] = np.inf
        norm_error[~visible] = np.inf
    if np.isnan(iou).any():
        raise InputError("NaN overlap on a valid frame (pytracking's convention stops here)")
    return iou, centre_error, norm_error, valid


def score_sequence(result: np.ndarray, ground_truth: np.ndarray, rule: str = "default",
                   visible: Optional[np.ndarray] = None, exclude_invalid: bool = False,
                   source: str = "result") -> SequenceScores:
    """Curves of one sequence under pytracking's ``rule`` (``uav``, ``lasot`` or ``default``).

    ``result`` is the file's boxes as read (any length); ``ground_truth`` the (N, 4) boxes of the
    benchmark; ``visible`` the per-frame visibility (``lasot`` only); ``exclude_invalid`` is
    pytracking's ``exclude_invalid_frames``. ``source`` names the result in messages.
    """
    if rule not in RULES:
        raise InputError(f"unknown pytracking rule {rule!r} (known: {', '.join(RULES)})")
    pred = np.asarray(result, dtype=np.float64).reshape(-1, 4)
    gt = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 4)
    if len(gt) == 0 or len(pred) == 0:
        raise InputError(f"{source}: empty sequence or result")
    check_result(pred, source)
    if rule != "uav" and np.isnan(gt).any():
        warnings.warn(ResultWarning(
            f"{source}: the ground truth holds NaN; pytracking stops here ('NaNs in annotation') outside its "
            "UAV rule; scored as its default branch without that check"))
    pred = fit_length(carry_zero_size_forward(pred, gt), len(gt), rule, source)
    pred[0] = gt[0]
    iou, centre_error, norm_error, valid = frame_errors(pred, gt, rule, visible)
    n_frames = int(valid.sum()) if exclude_invalid else len(gt)
    with np.errstate(invalid="ignore", divide="ignore"):
        scores = SequenceScores(
            (iou[:, None] > SUCCESS_THRESHOLDS[None, :]).sum(axis=0) / float(n_frames),
            (centre_error[:, None] <= PRECISION_THRESHOLDS[None, :]).sum(axis=0) / float(n_frames),
            (norm_error[:, None] <= NORM_PRECISION_THRESHOLDS[None, :]).sum(axis=0) / float(n_frames),
            n_frames,
        )
    scores.average_overlap = float(np.mean(iou[valid])) if valid.any() else float("nan")
    return scores
