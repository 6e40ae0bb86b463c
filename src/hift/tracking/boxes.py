"""User-given boxes: parsing ``X,Y,W,H`` and checking an initial box against the frame."""

from __future__ import annotations

import math
from typing import Sequence, Tuple

from hift.errors import InputError


def parse_box(text: str, what: str = "--init") -> Tuple[float, float, float, float]:
    """Parse ``"x,y,w,h"`` (commas, optional spaces) into four finite floats with w, h > 0."""
    parts = [p for p in str(text).replace(" ", ",").split(",") if p != ""]
    if len(parts) != 4:
        raise InputError(f"{what}: expected 4 comma-separated numbers X,Y,W,H, got {len(parts)} in {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError(f"{what}: {text!r} is not four numbers X,Y,W,H") from None
    check_box(values, what)
    return values


def check_box(box: Sequence[float], what: str = "box") -> None:
    """A box must be four finite numbers with positive width and height."""
    if len(box) != 4:
        raise InputError(f"{what}: expected 4 values x,y,w,h, got {len(box)}")
    if not all(math.isfinite(v) for v in box):
        raise InputError(f"{what}: {tuple(box)} has a non-finite value")
    if box[2] <= 0 or box[3] <= 0:
        raise InputError(f"{what}: width and height must be positive, got w={box[2]:g}, h={box[3]:g}")


def check_init_box(box: Sequence[float], frame_shape: Sequence[int], what: str = "--init") -> None:
    """The initial box may lie partly outside the frame (the published tracker pads), not wholly."""
    check_box(box, what)
    if box[2] < 1 or box[3] < 1:  # the template crop of a sub-pixel box is empty
        raise InputError(f"{what}: the box must be at least 1x1 pixel, got w={box[2]:g}, h={box[3]:g}")
    height, width = frame_shape[:2]
    x, y, w, h = box
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        raise InputError(f"{what}: box {tuple(box)} lies entirely outside the {width}x{height} frame")
