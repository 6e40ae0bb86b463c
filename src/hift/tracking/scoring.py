"""Scoring and box selection of the HiFT tracker (published convention, SiamRPN-style penalties).

All functions are pure numpy; cells are flattened row by row like the 11 x 11 grid.
"""

from __future__ import annotations

import numpy as np


def cosine_window(grid_size: int) -> np.ndarray:
    """Outer product of ``np.hanning(grid_size)`` with itself, flattened row by row."""
    hanning = np.hanning(grid_size)
    return np.outer(hanning, hanning).reshape(-1)


def softmax_foreground(cls1: np.ndarray) -> np.ndarray:
    """Foreground probability softmax(cls1)[1] per cell; ``cls1`` has shape (2, H, W)."""
    logits = np.asarray(cls1, dtype=np.float64).reshape(2, -1)
    logits = logits - logits.max(axis=0, keepdims=True)
    exp = np.exp(logits)
    return exp[1] / exp.sum(axis=0)


def combined_score(cls1: np.ndarray, cls2: np.ndarray, cls1_weight: float = 1.0, cls2_weight: float = 1.0) -> np.ndarray:
    """(softmax(cls1)[1] * w2 + cls2 * w3) / 2 per cell; ``cls2`` is the raw logit (no sigmoid)."""
    return (softmax_foreground(cls1) * cls1_weight + np.asarray(cls2, dtype=np.float64).reshape(-1) * cls2_weight) / 2


def size_with_context(width, height):
    """sqrt((w + p)(h + p)) with p = (w + h) / 2."""
    pad = (width + height) * 0.5
    return np.sqrt((width + pad) * (height + pad))


def change_ratio(ratio):
    """max(r, 1 / (r + 1e-5)): how far a ratio is from 1, symmetric in r and 1/r."""
    return np.maximum(ratio, 1.0 / (ratio + 1e-5))


def scale_ratio_penalty(pred_width, pred_height, target_width, target_height, penalty_k: float):
    """exp(-(r_c * s_c - 1) * k): penalise predicted boxes whose size or aspect ratio changed.

    ``target_width/height`` is the current target size already in search-crop pixels.
    """
    s_c = change_ratio(size_with_context(pred_width, pred_height) / size_with_context(target_width, target_height))
    r_c = change_ratio((target_width / (target_height + 1e-5)) / (pred_width / (pred_height + 1e-5)))
    return np.exp(-(r_c * s_c - 1) * penalty_k)


def windowed_score(score, penalty, window, window_influence: float):
    """penalty * score * (1 - influence) + window * influence."""
    return penalty * score * (1 - window_influence) + window * window_influence


def best_cell(score: np.ndarray, boxes: np.ndarray, target_size_on_crop, window: np.ndarray,
              window_influence: float, penalty_k: float):
    """(index of the best cell, scale/ratio penalty per cell): the published choice, the cell of the
    best penalised, windowed score. ``boxes``: (4, cells) cx, cy, w, h in crop pixels;
    ``target_size_on_crop``: the current (w, h) in crop pixels."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        penalty = scale_ratio_penalty(boxes[2], boxes[3], target_size_on_crop[0], target_size_on_crop[1], penalty_k)
        ranked = windowed_score(score, penalty, window, window_influence)
    # A cell whose predicted box has negative extent gets a NaN penalty (sqrt of a negative); the
    # published argmax would pick it. Rank such cells last; finite cases are unchanged.
    return int(np.argmax(np.where(np.isnan(ranked), -np.inf, ranked))), penalty


def smoothed_step(center: np.ndarray, size: np.ndarray, box: np.ndarray, rate: float, frame_shape,
                  min_size: float):
    """(new centre, new size) of the tracker step: the centre moved by ``box``'s offset (dx, dy), the
    size smoothed towards ``box``'s (w, h) at ``rate``; the centre clipped to the frame, each side
    to [min_size, the frame's side]. ``frame_shape``: (height, width)."""
    frame_height, frame_width = frame_shape[:2]
    cx = max(0.0, min(box[0] + center[0], frame_width))
    cy = max(0.0, min(box[1] + center[1], frame_height))
    width = max(min_size, min(size[0] * (1 - rate) + box[2] * rate, frame_width))
    height = max(min_size, min(size[1] * (1 - rate) + box[3] * rate, frame_height))
    return np.array([cx, cy]), np.array([width, height])
