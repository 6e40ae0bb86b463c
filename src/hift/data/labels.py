"""Training targets of HiFT on the 287 x 287 search crop (published label construction).

Everything here follows ``shared/reference/README.md`` ("Training targets"); the box is given as
corners (x1, y1, x2, y2) in pixels of the search crop, and the 11 x 11 grid is that of
:mod:`hift.models.grid` (cell (i, j) at x = 16 j + 63, y = 16 i + 63).

Targets of one pair (all float32, shapes as the network's outputs):

- ``cls1_label`` (1, 11, 11): the two-class label coded as in the published code,
  1 = positive, 0 = negative (sampled), -1 = unused, -2 = ignored. The loss uses only the cells
  equal to 1 and 0: 0.5 * NLL(positives) + 0.5 * NLL(negatives) on log-softmax.
- ``cls2_target`` (1, 11, 11): the "circular" label in [0, 1] (binary cross-entropy with logits),
  or, with ``cls2_label="rectangle"``, the rectangle label of the paper's "+HFT+RL" ablation.
- ``loc_target`` (4, 11, 11): (left, right, top, bottom) distances, encoded tanh(d / 143).
- ``loc_weight`` (1, 11, 11): the weight of each cell in the IoU loss.

Randomness (which unused cells become negatives, which quarter of the central cells get
regression weight 1.5) comes from a ``numpy.random.Generator`` passed in, so results are
reproducible.

Two quirks of the published code are deliberately *not* reproduced (the README names them):

1. the ignore band of ``cls1`` is clamped at the grid edge; the published slice start goes
   negative and wraps around to the opposite corner;
2. a box covering a single grid cell in both directions has a zero circular-label radius; the
   published code fails on the empty selection, here the centre cell gets cls2 target 1 and
   regression weight 1.

Not in the README but also made explicit here: the published code zeroes cells with d2 strictly
*greater* than the radius and, for radii below one cell, overwrites its own normalised values;
here every cell outside the disc (d2 >= r^2) is 0 and every cell inside gets the normalised value,
exactly as the README states the rule.

Rectangle label (ablation "+HFT+RL", our reading of the paper): the classification branch that
HiFT trains with the circular label is trained instead with the conventional rectangular label,
cls2 = 1 on every grid cell inside the box's grid rectangle (rows idx_y1..idx_y2, columns
idx_x1..idx_x2) and 0 elsewhere. Only the cls2 target changes; cls1, the regression target and
the (circular) regression weight stay as in HiFT.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Sequence, Tuple

import numpy as np

from hift.models.grid import GRID_SIZE, LOC_SCALE, OFFSET, STRIDE, cell_positions, encode_distances

POSITIVE, NEGATIVE, UNUSED, IGNORE = 1, 0, -1, -2

CLS2_RADIUS_DIVISOR = 1.2
LOC_WEIGHT_RADIUS_DIVISOR = 1.5
NEGATIVES_PER_POSITIVE = 2.5
CENTRAL_WEIGHT_THRESHOLD = 0.8
CENTRAL_WEIGHT = 1.5
# The published code measures squared distances in cells and adds 6.25e-6 to the range; in units of
# 4 x cells (as the README writes it) that is 16 * 6.25e-6 = 1e-4. Same ratios either way.
RANGE_EPSILON = 1e-4
CELL_UNIT = 4.0


@dataclass(frozen=True)
class GridExtent:
    """Grid cells covered by a box: inclusive column range x1..x2 and row range y1..y2."""

    x1: int
    y1: int
    x2: int
    y2: int

    @property
    def width(self) -> int:
        return self.x2 - self.x1 + 1

    @property
    def height(self) -> int:
        return self.y2 - self.y1 + 1


def grid_extent(box: Sequence[float], grid_size: int = GRID_SIZE, stride: int = STRIDE,
                offset: int = OFFSET) -> GridExtent:
    """Grid indices of a corner box: idx = clip(int((coord - 63) / 16), 0, grid - 1).

    ``int`` truncates toward zero, as the published ``np.int32`` cast does.
    """
    idx = [min(grid_size - 1, max(0, int((float(c) - offset) / stride))) for c in box]
    return GridExtent(*idx)


def cls1_structure(extent: GridExtent, grid_size: int = GRID_SIZE) -> np.ndarray:
    """The deterministic part of the cls1 label: 1 positive, -2 ignored, -1 everything else.

    Ignored: rows [y1 - h//4, y2 + h//4] x columns [x1 - w//4, x2 + w//4], clamped at the grid edge.
    Positive (takes precedence): rows [y1 + h//4, y2 - h//4] x columns [x1 + w//4, x2 - w//4].
    """
    label = np.full((grid_size, grid_size), UNUSED, dtype=np.float32)
    qw, qh = extent.width // 4, extent.height // 4
    r0, r1 = max(0, extent.y1 - qh), min(grid_size - 1, extent.y2 + qh)
    c0, c1 = max(0, extent.x1 - qw), min(grid_size - 1, extent.x2 + qw)
    label[r0:r1 + 1, c0:c1 + 1] = IGNORE
    label[extent.y1 + qh:extent.y2 - qh + 1, extent.x1 + qw:extent.x2 - qw + 1] = POSITIVE
    return label


def sample_negatives(label: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Turn ``count`` randomly chosen unused cells (-1) of ``label`` into negatives (0), in place.

    When fewer unused cells exist, all of them become negatives.
    """
    flat = label.reshape(-1)
    candidates = np.flatnonzero(flat == UNUSED)
    if count >= candidates.size:
        chosen = candidates
    else:
        chosen = rng.choice(candidates, size=count, replace=False)
    flat[chosen] = NEGATIVE
    return label


def circular_map(extent: GridExtent, radius_divisor: float, grid_size: int = GRID_SIZE) -> np.ndarray:
    """The published "circular" map: 1 at the box centre falling linearly in d2 to ~0 at the rim.

    d2 = (4 (i - c_i))^2 + (4 (j - c_j))^2 with c_i = (y1 + y2) / 2, c_j = (x1 + x2) / 2 (grid
    indices); cells with d2 < (4 (w//2 + h//2) / divisor)^2 get 1 - (d2 - min) / (max - min + 1e-4),
    min and max taken over those cells; all other cells 0. When no cell is inside (a box of one grid
    cell: zero radius) the centre cell ((x1 + x2) // 2, (y1 + y2) // 2) gets 1.
    """
    rows = np.arange(grid_size, dtype=np.float64)[:, None]
    cols = np.arange(grid_size, dtype=np.float64)[None, :]
    ci = (extent.y1 + extent.y2) / 2
    cj = (extent.x1 + extent.x2) / 2
    d2 = (CELL_UNIT * (rows - ci)) ** 2 + (CELL_UNIT * (cols - cj)) ** 2
    radius = CELL_UNIT * (extent.width // 2 + extent.height // 2) / radius_divisor
    inside = d2 < radius ** 2
    out = np.zeros((grid_size, grid_size), dtype=np.float64)
    if inside.any():
        values = d2[inside]
        low, high = values.min(), values.max()
        out[inside] = 1.0 - (values - low) / (high - low + RANGE_EPSILON)
    else:
        out[(extent.y1 + extent.y2) // 2, (extent.x1 + extent.x2) // 2] = 1.0
    return out


def rectangle_map(extent: GridExtent, grid_size: int = GRID_SIZE) -> np.ndarray:
    """Rectangle label ("+HFT+RL"): 1 on the cells of the box's grid rectangle, 0 elsewhere."""
    out = np.zeros((grid_size, grid_size), dtype=np.float64)
    out[extent.y1:extent.y2 + 1, extent.x1:extent.x2 + 1] = 1.0
    return out


def regression_weight(extent: GridExtent, rng: np.random.Generator, grid_size: int = GRID_SIZE) -> np.ndarray:
    """Circular map with radius divisor 1.5, then a random quarter (floor) of the cells whose weight
    exceeds 0.8 set to 1.5."""
    weight = circular_map(extent, LOC_WEIGHT_RADIUS_DIVISOR, grid_size)
    central = np.flatnonzero(weight.reshape(-1) > CENTRAL_WEIGHT_THRESHOLD)
    keep = central.size // 4
    if keep:
        chosen = rng.choice(central, size=keep, replace=False)
        weight.reshape(-1)[chosen] = CENTRAL_WEIGHT
    return weight


def regression_target(box: Sequence[float], grid_size: int = GRID_SIZE) -> np.ndarray:
    """(left, right, top, bottom) = (px - x1, x2 - px, py - y1, y2 - py) at every cell, tanh-encoded.

    Cell positions are max(0, 16 j + 63) and max(0, 16 i + 63) (the max is a no-op on this grid but
    part of the published rule). Returns (4, grid, grid) float32.
    """
    x1, y1, x2, y2 = (float(c) for c in box)
    positions = np.maximum(0.0, cell_positions(grid_size))
    px, py = positions[0], positions[1]
    distances = np.stack([px - x1, x2 - px, py - y1, y2 - py])
    return encode_distances(distances, LOC_SCALE).astype(np.float32)


def make_targets(box: Sequence[float], rng: np.random.Generator, *, negative: bool = False,
                 cls2_label: str = "circular", grid_size: int = GRID_SIZE) -> Dict[str, np.ndarray]:
    """All targets of one pair whose target lies at corner ``box`` (x1, y1, x2, y2) on the search crop.

    ``negative=True`` is a negative pair (the search crop shows a different object): no cell is
    positive; the cells that would have been positive for ``box`` are all negatives, plus
    2.5 x that many randomly chosen other cells; cls2 is 0 everywhere and the regression weight is
    0 everywhere (the published HiFT code instead labels negative pairs as if they were positive;
    see :class:`hift.data.pairs.PairSampler` for that option).

    ``cls2_label``: ``"circular"`` (HiFT) or ``"rectangle"`` (the "+HFT+RL" ablation).
    Returns float32 arrays ``cls1_label`` (1,g,g), ``cls2_target`` (1,g,g), ``loc_target`` (4,g,g),
    ``loc_weight`` (1,g,g).
    """
    if cls2_label not in ("circular", "rectangle"):
        raise ValueError(f"cls2_label must be 'circular' or 'rectangle', got {cls2_label!r}")
    extent = grid_extent(box, grid_size)
    cls1 = cls1_structure(extent, grid_size)
    num_positive = int((cls1 == POSITIVE).sum())
    if negative:
        cls1[cls1 == POSITIVE] = NEGATIVE
        cls1[cls1 == IGNORE] = UNUSED
        sample_negatives(cls1, int(num_positive * NEGATIVES_PER_POSITIVE), rng)
        cls2 = np.zeros((grid_size, grid_size))
        weight = np.zeros((grid_size, grid_size))
    else:
        sample_negatives(cls1, int(num_positive * NEGATIVES_PER_POSITIVE), rng)
        if cls2_label == "circular":
            cls2 = circular_map(extent, CLS2_RADIUS_DIVISOR, grid_size)
        else:
            cls2 = rectangle_map(extent, grid_size)
        weight = regression_weight(extent, rng, grid_size)
    return {
        "cls1_label": cls1[None].astype(np.float32),
        "cls2_target": cls2[None].astype(np.float32),
        "loc_target": regression_target(box, grid_size),
        "loc_weight": weight[None].astype(np.float32),
    }


def label_counts(cls1_label: np.ndarray) -> Tuple[int, int, int, int]:
    """(positives, negatives, unused, ignored) cells of a cls1 label, for checks and logs."""
    return tuple(int((cls1_label == code).sum()) for code in (POSITIVE, NEGATIVE, UNUSED, IGNORE))
