"""Oracle boxes: a tracker's results with one part of every box taken from the ground truth, to
split its error into position and size.

``gt_size`` keeps each box's centre and gives it the ground truth's width and height; its success
AUC is what the tracker would score if it sized the target perfectly. ``gt_centre`` keeps each
box's width and height about the ground truth's centre; its success AUC is what perfect
localisation would score (and its precision is 1 wherever the tracker output a box). The gap
between a tracker's AUC and each oracle's says which of the two costs it more.

Centres are ``(x + w / 2, y + h / 2)``; any centre ``x + (w + c) / 2`` (pysot's and got10k's
``c = -1`` included) is kept as well, so precision is unchanged by ``gt_size``. Frames where the
tracker's box or the ground truth is not finite, or the ground truth has no positive size, keep the
tracker's box: the convention scores them as it scores the tracker.
"""

from __future__ import annotations

from typing import Callable, Dict

import numpy as np

from hift.errors import InputError


def _usable(boxes: np.ndarray, ground_truth: np.ndarray) -> np.ndarray:
    """Frames where both boxes are finite and the ground truth has a positive width and height."""
    with np.errstate(invalid="ignore"):
        return (np.isfinite(boxes).all(axis=1) & np.isfinite(ground_truth).all(axis=1)
                & (ground_truth[:, 2] > 0) & (ground_truth[:, 3] > 0))


def _pair(boxes, ground_truth):
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    ground_truth = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 4)
    if len(boxes) != len(ground_truth):
        raise InputError(f"oracle boxes: {len(boxes)} result boxes for {len(ground_truth)} ground-truth frames")
    return boxes, ground_truth


def _recombined(boxes, ground_truth, centre_from_ground_truth: bool) -> np.ndarray:
    """Boxes with the centre of one of the two and the width and height of the other, on usable frames."""
    boxes, ground_truth = _pair(boxes, ground_truth)
    centre_source, size_source = (ground_truth, boxes) if centre_from_ground_truth else (boxes, ground_truth)
    out = boxes.copy()
    keep = _usable(boxes, ground_truth)
    centres = centre_source[keep, :2] + centre_source[keep, 2:4] / 2
    out[keep, 2:4] = size_source[keep, 2:4]
    out[keep, :2] = centres - size_source[keep, 2:4] / 2
    return out


def with_ground_truth_size(boxes, ground_truth) -> np.ndarray:
    """(N, 4) x, y, w, h boxes with the ground truth's w, h about their own centres."""
    return _recombined(boxes, ground_truth, centre_from_ground_truth=False)


def with_ground_truth_centre(boxes, ground_truth) -> np.ndarray:
    """(N, 4) x, y, w, h boxes moved, size kept, so that their centres are the ground truth's."""
    return _recombined(boxes, ground_truth, centre_from_ground_truth=True)


ORACLES: Dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "gt_size": with_ground_truth_size,
    "gt_centre": with_ground_truth_centre,
}


def oracle_name(tracker: str, oracle: str) -> str:
    """The report row of ``tracker`` under ``oracle``: ``NAME+gt_size``."""
    return f"{tracker}+{oracle}"


def check_oracle(oracle: str) -> str:
    """``oracle`` when it names one of :data:`ORACLES`, else InputError."""
    if oracle not in ORACLES:
        raise InputError(f"unknown oracle {oracle!r} (known: {', '.join(ORACLES)})")
    return oracle


def apply_oracle(oracle: str, boxes, ground_truth) -> np.ndarray:
    """``boxes`` under the oracle named ``oracle``. Where the result file and the annotation differ
    in length (pytracking scores files as written), the frames both have are replaced."""
    check_oracle(oracle)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    ground_truth = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 4)
    n = min(len(boxes), len(ground_truth))
    out = boxes.copy()
    out[:n] = ORACLES[oracle](boxes[:n], ground_truth[:n])
    return out
