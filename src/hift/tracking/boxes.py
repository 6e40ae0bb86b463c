"""User-given boxes: parsing ``X,Y,W,H`` and checking an initial box against the frame."""

from __future__ import annotations

import math
import re
from typing import Sequence, Tuple

from hift.errors import InputError


_SEPARATOR = re.compile(r"\s*,\s*|\s+")


def parse_box(text: str, what: str = "--init") -> Tuple[float, float, float, float]:
    """Parse ``"x,y,w,h"`` (commas, optional spaces; or spaces alone) into four finite floats
    with w, h > 0. An empty field (``1,,2,3``) or a digit separator (``1_0``) is refused: both are
    more likely typos than the box meant."""
    parts = _SEPARATOR.split(str(text).strip())
    if len(parts) != 4 or "" in parts:
        empty = " (an empty field)" if "" in parts and parts != [""] else ""
        count = 0 if parts == [""] else len(parts)
        raise InputError(f"{what}: expected 4 comma-separated numbers X,Y,W,H, got {count}{empty} in {text!r}")
    values = []
    for part in parts:
        try:
            if "_" in part:  # float() reads 1_0 as 10
                raise ValueError
            values.append(float(part))
        except ValueError:
            raise InputError(f"{what}: {text!r} is not four numbers X,Y,W,H ({part!r} is not a number)") from None
    values = tuple(values)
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

