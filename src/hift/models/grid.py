"""The 11 x 11 output grid of HiFT and its box coding (published convention).

Cell (row i, column j) sits at x = 16 j + 63, y = 16 i + 63 on the 287 x 287 search crop. The
``loc`` map holds (left, right, top, bottom) distances from the cell to the box edges, encoded as
tanh(d / 143); 143 = 287 // 2. These functions take numpy arrays or torch tensors.
"""

from __future__ import annotations

import numpy as np

STRIDE = 16
OFFSET = 63
GRID_SIZE = 11
SEARCH_SIZE = 287
LOC_SCALE = SEARCH_SIZE // 2  # 143
TANH_CLIP = 0.99


def cell_positions(grid_size: int = GRID_SIZE, stride: int = STRIDE, offset: int = OFFSET) -> np.ndarray:
    """Pixel position of each cell on the search crop: array (2, grid, grid) of (x, y)."""
    coords = stride * np.arange(grid_size, dtype=np.float64) + offset
    xs = np.tile(coords[None, :], (grid_size, 1))
    ys = np.tile(coords[:, None], (1, grid_size))
    return np.stack([xs, ys])


def encode_distances(distances, scale: float = LOC_SCALE):
    """Encode (left, right, top, bottom) pixel distances as tanh(d / scale)."""
    if isinstance(distances, np.ndarray):
        return np.tanh(distances / scale)
    return (distances / scale).tanh()


def decode_distances(loc, scale: float = LOC_SCALE):
    """Inverse of :func:`encode_distances`: clip to [-0.99, 0.99], atanh, times ``scale``."""
    if isinstance(loc, np.ndarray):
        loc = np.clip(loc, -TANH_CLIP, TANH_CLIP)
        return np.arctanh(loc) * scale
    return loc.clamp(-TANH_CLIP, TANH_CLIP).atanh() * scale


def distances_to_boxes(distances, positions):
    """(left, right, top, bottom) distances at cell ``positions`` (x, y) -> boxes (x1, y1, x2, y2).

    ``distances`` has the four channels on axis -3 (shape (..., 4, H, W)), ``positions`` is
    (2, H, W). Returns (..., 4, H, W) corner boxes.
    """
    left, right, top, bottom = (distances[..., k, :, :] for k in range(4))
    px, py = positions[0], positions[1]
    parts = [px - left, py - top, px + right, py + bottom]
    if isinstance(distances, np.ndarray):
        return np.stack(parts, axis=-3)
    import torch

    return torch.stack(parts, dim=-3)


def decode_loc_to_center_boxes(loc: np.ndarray) -> np.ndarray:
    """Tracker decoding of one ``loc`` map (4, 11, 11) -> (4, 121) boxes (cx, cy, w, h).

    Centres are offsets from the search-crop centre (cell position minus 143), as the published
    tracker uses them: width = left + right, cx = cell x - left + width / 2 (likewise y).
    Cells are flattened row by row.
    """
    distances = decode_distances(np.asarray(loc, dtype=np.float64))
    grid = loc.shape[-1]
    positions = cell_positions(grid) - LOC_SCALE
    left, right, top, bottom = distances
    width = left + right
    height = top + bottom
    cx = positions[0] - left + width / 2
    cy = positions[1] - top + height / 2
    return np.stack([cx, cy, width, height]).reshape(4, -1)
