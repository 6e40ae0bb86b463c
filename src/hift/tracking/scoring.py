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
