"""One-pass evaluation (OPE) metrics under the three conventions in use, as small pure functions.

Boxes are ``(x, y, w, h)`` rows, (x, y) the top-left corner, in pixels. Every convention scores
each sequence on its own and then takes the plain mean over sequences (sequences weigh equally):

- success curve: for 21 overlap thresholds t from 0 to 1 in steps of 0.05, the fraction of frames
  with IoU > t; **success AUC** is the mean of the 21 values;
- precision curve: for 51 thresholds d = 0..50 px, the fraction of frames whose centre distance is
  <= d; **precision** is the value at 20 px;
- normalized precision: the same with centres divided by the ground-truth (w, h), thresholds
  0.00..0.50; reported at 0.20.

The conventions differ only in which frames count and how (``CONVENTIONS``):

``hift`` (default): the toolkit bundled with the published HiFT code (pysot's ``OPEBenchmark``
with the ``w > 0 and h > 0`` mask), which produced the paper's numbers. IoU without the +1 pixel;
centres at ``x + (w - 1) / 2``. Success: a frame whose ground truth does not have w > 0 and h > 0
(NaN included) gets IoU -1 and fails every threshold, also t = 0. Precision: a frame whose
ground-truth centre does not have both coordinates > 0 gets distance -1 and so counts as a hit.
The denominator is every frame of the sequence. Thresholds ``np.arange(0, 1.05, 0.05)``.

``pysot``: pysot-toolkit (``StrangerZhang/pysot-toolkit``): the same, except that success needs
all of x, y, w, h > 0 (a target touching the left or top border fails).

``got10k``: got10k 0.1.3's ``ExperimentOTB`` family. The first result box is replaced by the
ground truth. On the UAV123 family (UAV123, UAV123_10fps, UAV20L: ``ExperimentUAV123``) frames
with NaN ground truth are dropped from the sequence (also from the denominator); elsewhere nothing
is masked, so a NaN frame fails both success and precision. IoU ``inter / (union + eps)``,
thresholds ``np.linspace(0, 1, 21)``. got10k defines no normalized precision; hift reports it
over the same frames with pysot's normalisation and no masking.

Frames flagged absent by the benchmark (LaSOT full occlusion / out of view, GOT-10k absence) follow
pysot-toolkit's LaSOT rule under ``hift`` and ``pysot``: they are left out of the scores but stay
in the denominator. got10k's OTB-style experiments know no absence flag: they are scored like any
frame whose ground truth is NaN.

Three more conventions have their own modules: ``pytracking`` (pytracking's OPE analysis, the
same three scores under its frame rules: :mod:`hift.evaluation.pytracking`), ``got10k_ao``
(GOT-10k's AO and success rates: :mod:`hift.evaluation.got10k_metrics`) and ``vot`` (VOT's
reset-based accuracy, robustness and EAO: :mod:`hift.evaluation.vot`). ``CONVENTIONS`` holds the
three above, which score any result file; ``ALL_CONVENTIONS`` every one ``hift eval`` knows.
"""

from __future__ import annotations

from typing import Iterable, List, Optional, Sequence

import numpy as np

from hift.errors import InputError
from hift.evaluation.scores import NORM_PRECISION_AT, PRECISION_AT, SequenceScores  # noqa: F401 (re-exported)

CONVENTIONS = ("hift", "pysot", "got10k")
#: Every convention of ``hift eval --convention``.
ALL_CONVENTIONS = CONVENTIONS + ("pytracking", "got10k_ao", "vot")
#: Conventions whose scores are the OPE success / precision / normalized precision curves.
OPE_CONVENTIONS = CONVENTIONS + ("pytracking",)

#: One JSON key and one display name per measure, used by every output.
MEASURE_NAMES = {
    "success_auc": "Success AUC",
    "precision_20": "Precision@20px",
    "norm_precision_20": "Norm.Prec@0.2",
    "ao": "AO",
    "sr_50": "SR@0.5",
    "sr_75": "SR@0.75",
    "accuracy": "Accuracy",
    "robustness": "Robustness",
    "failures": "Failures",
    "eao": "EAO",
    "fps": "FPS",
}

#: The measures (table columns) of each convention, the first one ranks the trackers.
CONVENTION_MEASURES = {
    **{c: ("success_auc", "precision_20", "norm_precision_20", "fps") for c in OPE_CONVENTIONS},
    "got10k_ao": ("ao", "sr_50", "sr_75", "fps"),
    "vot": ("eao", "accuracy", "robustness", "failures", "fps"),
}

#: Datasets on which got10k drops NaN ground-truth frames (its ExperimentUAV123).
GOT10K_NAN_DROPPING = ("UAV123", "UAV123_10fps", "UAV20L")

#: Overlap thresholds of pysot-toolkit and HiFT's toolkit (21 values, float rounding as there).
SUCCESS_THRESHOLDS = np.arange(0, 1.05, 0.05)
#: Overlap thresholds of got10k (21 values).
SUCCESS_THRESHOLDS_GOT10K = np.linspace(0, 1, 21)
#: Centre distance thresholds in pixels, 0..50.
PRECISION_THRESHOLDS = np.arange(0, 51, 1)
#: Normalized centre distance thresholds, 0.00..0.50.
NORM_PRECISION_THRESHOLDS = np.arange(0, 51, 1) / 100.0



def check_convention(convention: str, known: Sequence[str] = CONVENTIONS) -> str:
    """Return ``convention`` if in ``known``, else raise InputError listing the known ones."""
    if convention not in known:
        raise InputError(f"unknown convention {convention!r} (known: {', '.join(known)})")
    return convention


def box_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """IoU of paired boxes without the +1 pixel: ``[x, x+w) x [y, y+h)``, clipped to [0, 1].

    pysot's ``overlap_ratio``: intersection / (area_a + area_b - intersection). NaN where a box
    is NaN or the union is 0 (such a frame fails every threshold, as NaN > t is false).
    """
    a = np.asarray(boxes_a, dtype=np.float64)
    b = np.asarray(boxes_b, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        left = np.maximum(a[:, 0], b[:, 0])
        right = np.minimum(a[:, 0] + a[:, 2], b[:, 0] + b[:, 2])
        top = np.maximum(a[:, 1], b[:, 1])
        bottom = np.minimum(a[:, 1] + a[:, 3], b[:, 1] + b[:, 3])
        inter = np.maximum(0, right - left) * np.maximum(0, bottom - top)
        union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
        iou = inter / union
        return np.maximum(np.minimum(1, iou), 0)


def box_iou_got10k(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """got10k's ``rect_iou``: like :func:`box_iou` but ``inter / (union + eps)``, clipped."""
    a = np.asarray(boxes_a, dtype=np.float64)
    b = np.asarray(boxes_b, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        x1 = np.maximum(a[:, 0], b[:, 0])
        y1 = np.maximum(a[:, 1], b[:, 1])
        x2 = np.minimum(a[:, 0] + a[:, 2], b[:, 0] + b[:, 2])
        y2 = np.minimum(a[:, 1] + a[:, 3], b[:, 1] + b[:, 3])
        inter = np.maximum(x2 - x1, 0) * np.maximum(y2 - y1, 0)
        union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
        return np.clip(inter / (union + np.finfo(float).eps), 0.0, 1.0)


def box_centres(boxes: np.ndarray) -> np.ndarray:
    """Centres ``(x + (w - 1) / 2, y + (h - 1) / 2)`` of (N, 4) boxes, as in pysot and got10k."""
    boxes = np.asarray(boxes, dtype=np.float64)
    return boxes[:, :2] + (boxes[:, 2:4] - 1) / 2


def centre_distance(centres_a: np.ndarray, centres_b: np.ndarray) -> np.ndarray:
    """Euclidean distance between paired centres (NaN where either is NaN)."""
    return np.sqrt(np.sum((np.asarray(centres_a) - np.asarray(centres_b)) ** 2, axis=1))


def success_curve(ious: np.ndarray, n_frames: int, thresholds: np.ndarray = SUCCESS_THRESHOLDS) -> np.ndarray:
    """Fraction of ``n_frames`` with IoU > t for each threshold (IoU -1 or NaN never passes)."""
    ious = np.asarray(ious, dtype=np.float64)
    if n_frames <= 0:
        return np.zeros(len(thresholds))
    with np.errstate(invalid="ignore"):
        return (ious[:, None] > thresholds[None, :]).sum(axis=0) / float(n_frames)


def precision_curve(distances: np.ndarray, n_frames: int, thresholds: np.ndarray = PRECISION_THRESHOLDS) -> np.ndarray:
    """Fraction of ``n_frames`` with distance <= d for each threshold (-1 always passes, NaN never)."""
    distances = np.asarray(distances, dtype=np.float64)
    if n_frames <= 0:
        return np.zeros(len(thresholds))
    with np.errstate(invalid="ignore"):
        return (distances[:, None] <= thresholds[None, :]).sum(axis=0) / float(n_frames)


def success_mask(ground_truth: np.ndarray, convention: str) -> np.ndarray:
    """Frames scored for success: hift needs w > 0 and h > 0, pysot all of x, y, w, h > 0."""
    gt = np.asarray(ground_truth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        if convention == "pysot":
            return np.all(gt > 0, axis=1)
        return np.all(gt[:, 2:4] > 0, axis=1)


def _pysot_like_scores(result: np.ndarray, gt: np.ndarray, convention: str,
                       absent: Optional[np.ndarray]) -> SequenceScores:
    n_frames = len(gt)  # the denominator is every frame, absent ones included
    if absent is not None:
        keep = ~np.asarray(absent, dtype=bool)
        gt, result = gt[keep], result[keep]
    ious = np.full(len(gt), -1.0)
    mask = success_mask(gt, convention)
    ious[mask] = box_iou(gt[mask], result[mask])

    gt_centres, result_centres = box_centres(gt), box_centres(result)
    distances = np.full(len(gt), -1.0)
    with np.errstate(invalid="ignore"):
        mask = np.all(gt_centres > 0, axis=1)
    distances[mask] = centre_distance(gt_centres[mask], result_centres[mask])

    with np.errstate(invalid="ignore", divide="ignore"):
        gt_size = gt[:, 2:4] + 1e-16
        gt_norm, result_norm = gt_centres / gt_size, result_centres / gt_size
        norm_distances = np.full(len(gt), -1.0)
        mask = np.all(gt_norm > 0, axis=1)
        norm_distances[mask] = centre_distance(gt_norm[mask], result_norm[mask])
    return SequenceScores(
        success_curve(ious, n_frames, SUCCESS_THRESHOLDS),
        precision_curve(distances, n_frames, PRECISION_THRESHOLDS),
        precision_curve(norm_distances, n_frames, NORM_PRECISION_THRESHOLDS),
        n_frames,
    )


def _got10k_scores(result: np.ndarray, gt: np.ndarray, dataset: str) -> SequenceScores:
    result = result.copy()
    result[0] = gt[0]
    if dataset in GOT10K_NAN_DROPPING:
        keep = ~np.any(np.isnan(gt), axis=1)
        gt, result = gt[keep], result[keep]
    n_frames = len(gt)
    ious = box_iou_got10k(result, gt)
    gt_centres, result_centres = box_centres(gt), box_centres(result)
    distances = centre_distance(result_centres, gt_centres)
    with np.errstate(invalid="ignore", divide="ignore"):
        gt_size = gt[:, 2:4] + 1e-16
        norm_distances = centre_distance(result_centres / gt_size, gt_centres / gt_size)
    return SequenceScores(
        success_curve(ious, n_frames, SUCCESS_THRESHOLDS_GOT10K),
        precision_curve(distances, n_frames, PRECISION_THRESHOLDS),
        precision_curve(norm_distances, n_frames, NORM_PRECISION_THRESHOLDS),
        n_frames,
    )


def score_sequence(result: np.ndarray, ground_truth: np.ndarray, convention: str = "hift",
                   dataset: str = "", absent: Optional[np.ndarray] = None) -> SequenceScores:
    """Score one sequence: ``result`` and ``ground_truth`` are (N, 4) arrays of the same length.

    ``dataset`` matters only for ``got10k`` (NaN frames dropped on the UAV123 family) and
    ``pytracking`` (its rule, :func:`hift.evaluation.pytracking.rule_for`); ``absent`` (bool per
    frame) for ``hift``/``pysot`` (see the module docstring) and ``pytracking`` (LaSOT visibility).
    """
    check_convention(convention, OPE_CONVENTIONS)
    if convention == "pytracking":
        from hift.evaluation import pytracking

        visible = None if absent is None else ~np.asarray(absent, dtype=bool)
        return pytracking.score_sequence(result, ground_truth, pytracking.rule_for(dataset), visible)
    result = np.asarray(result, dtype=np.float64).reshape(-1, 4)
    gt = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 4)
    if len(result) != len(gt):
        raise InputError(f"{len(result)} result boxes for {len(gt)} ground-truth frames")
    if len(gt) == 0:
        raise InputError("empty sequence: no ground-truth frames")
    if convention == "got10k":
        return _got10k_scores(result, gt, dataset)
    return _pysot_like_scores(result, gt, convention, absent)


def mean_scores(scores: Iterable[SequenceScores]) -> SequenceScores:
    """Mean curves over sequences, each sequence weighing the same (not each frame)."""
    scores = list(scores)
    if not scores:
        raise InputError("no sequences to average")
    overlaps = [s.average_overlap for s in scores]
    return SequenceScores(
        np.mean([s.success_curve for s in scores], axis=0),
        np.mean([s.precision_curve for s in scores], axis=0),
        np.mean([s.norm_precision_curve for s in scores], axis=0),
        int(sum(s.n_frames for s in scores)),
        float(np.mean(overlaps)) if all(o is not None for o in overlaps) else None,
    )


def mean_fps(times_per_sequence: Sequence[np.ndarray], convention: str = "hift") -> Optional[float]:
    """Tracking speed from per-frame seconds, one array per sequence that has a time file.

    ``got10k``: its rule, the mean over sequences of ``mean(1 / t)`` over frames with t > 0.
    ``hift``/``pysot``: frames / seconds summed over all sequences (what HiFT's test script
    prints per sequence, pooled). None when no time is known.
    """
    times: List[np.ndarray] = [np.asarray(t, dtype=np.float64).ravel() for t in times_per_sequence]
    if convention == "got10k":
        speeds = [np.mean(1.0 / t[t > 0]) for t in times if np.any(t > 0)]
        return float(np.mean(speeds)) if speeds else None
    total_time = float(sum(np.nansum(t) for t in times))
    total_frames = int(sum(len(t) for t in times))
    if total_time <= 0 or total_frames == 0:
        return None
    return total_frames / total_time
