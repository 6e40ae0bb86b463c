"""Square crops around a target, as the published tracker (pysot's ``get_subwindow``) cuts them.

Conventions (from the published implementation):
- a side of ``crop_size`` pixels around centre c starts at floor(c - (crop_size + 1) / 2 + 0.5);
- pixels outside the image take the per-channel mean of the first frame, stored as uint8
  (the published code writes the float mean into a uint8 buffer, which truncates it);
- the patch is resized to ``output_size`` with OpenCV's default bilinear ``cv2.resize``, skipped
  when the sizes are equal.
"""

from __future__ import annotations

import math
from typing import Sequence, Tuple

import cv2
import numpy as np


def context_size(width: float, height: float, context_amount: float = 0.5) -> float:
    """Side of the square template region: sqrt((w + p)(h + p)) with p = context * (w + h)."""
    pad = context_amount * (width + height)
    return math.sqrt((width + pad) * (height + pad))


def crop_window(center: Sequence[float], crop_size: int) -> Tuple[int, int]:
    """Top-left pixel (x, y) of the ``crop_size`` square around ``center`` (published rounding)."""
    half = (crop_size + 1) / 2
    return int(math.floor(center[0] - half + 0.5)), int(math.floor(center[1] - half + 0.5))


# A target box far larger than the frame would need a huge padded buffer (a 100k-pixel box: tens
# of GB). Above this side, the patch is resampled straight from the image instead; the published
# path, exact to the pixel, is kept for every ordinary size.
MAX_EXACT_CROP = 4096


def _crop_patch_scaled(image, x0, y0, output_size, crop_size, pad_values):
    scale = output_size / crop_size
    # output pixel u samples crop pixel (u + 0.5) / scale - 0.5, as cv2.resize's bilinear mapping
    matrix = np.array([[scale, 0.0, -x0 * scale + 0.5 * scale - 0.5],
                       [0.0, scale, -y0 * scale + 0.5 * scale - 0.5]])
    fill = tuple(float(v) for v in np.asarray(pad_values, dtype=np.float64).astype(np.uint8))
    return cv2.warpAffine(image, matrix, (output_size, output_size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=fill)


def crop_patch(image: np.ndarray, center: Sequence[float], output_size: int, crop_size: int,
               pad_values: np.ndarray) -> np.ndarray:
    """Cut the ``crop_size`` square around ``center`` from ``image`` (H, W, C uint8), padding with
    ``pad_values`` outside the image, and resize it to ``output_size``. Returns (out, out, C) uint8."""
    crop_size = int(crop_size)
    if crop_size < 1:
        raise ValueError(f"crop size must be at least 1 pixel, got {crop_size}")
    height, width = image.shape[:2]
    x0, y0 = crop_window(center, crop_size)
    if crop_size > MAX_EXACT_CROP and crop_size > 2 * max(height, width):
        return _crop_patch_scaled(image, x0, y0, output_size, crop_size, pad_values)
    x1, y1 = x0 + crop_size, y0 + crop_size
    if x0 >= 0 and y0 >= 0 and x1 <= width and y1 <= height:
        patch = image[y0:y1, x0:x1]
    else:
        fill = np.asarray(pad_values, dtype=np.float64).astype(np.uint8)
        patch = np.empty((crop_size, crop_size, image.shape[2]), dtype=np.uint8)
        patch[:] = fill
        sx0, sy0 = max(x0, 0), max(y0, 0)
        sx1, sy1 = min(x1, width), min(y1, height)
        if sx1 > sx0 and sy1 > sy0:
            patch[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = image[sy0:sy1, sx0:sx1]
    if crop_size != output_size:
        patch = cv2.resize(patch, (output_size, output_size))
    return patch


def patch_to_tensor_layout(patch: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR -> (1, 3, H, W) float32 0..255, the network's input layout."""
    return np.ascontiguousarray(patch.transpose(2, 0, 1)[None], dtype=np.float32)
