"""The one reader of box files: ground-truth annotations and pysot-format results alike.

One ``x,y,w,h`` line per frame. Tolerant of what other toolkits write: commas, tabs or spaces
(mixed too) between values, ``nan``/``NaN`` values (kept as NaN, with a warning unless asked
not to), a UTF-8 byte order mark and trailing blank lines. Anything else (a word, a line with
other than 4 values, a blank line between boxes) is an InputError naming ``file:line``, because
a silently skipped line would shift every later frame against its ground truth.
"""

from __future__ import annotations

import io
import math
import re
import warnings
from pathlib import Path
from typing import List, Optional, Union

import numpy as np

from hift.errors import InputError


_SEPARATORS = re.compile(r"[,\s]+")
_LINE_SEPARATORS = re.compile(r"[ \t]*[,\t ][ \t]*")


class ResultWarning(UserWarning):
    """Something odd but usable in a result or annotation file (NaN values)."""


def parse_boxes(text: str, source: str = "<text>", values_per_line: int = 4,
                allow_nan: bool = True, warn_nan: bool = True) -> np.ndarray:
    """Parse box lines of ``text`` into an (N, values_per_line) float array.

    ``source`` names the file in messages (``source:line``). A UTF-8 byte order mark is skipped;
    values beyond +-1e12 (no image is that large: they overflow the scores' arithmetic) are
    taken as NaN, with one warning.
    """
    if text.startswith("\ufeff"):  # written by some Windows editors
        text = text[1:]
    fast = _parse_fast(text, values_per_line)
    if fast is not None and (allow_nan or not np.isnan(fast).any()):
        if warn_nan and np.isnan(fast).any():
            rows = np.flatnonzero(np.isnan(fast).any(axis=1))
            warnings.warn(ResultWarning(
                f"{source}:{rows[0] + 1}: {len(rows)} line(s) with NaN values, scored as failed frames"))
        return _absurd_as_nan(fast, source)
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    rows = [_parse_line(line, number, source, values_per_line, allow_nan) for number, line in enumerate(lines, start=1)]
    nan_lines = [number for number, row in enumerate(rows, start=1) if any(math.isnan(v) for v in row)]
    if not rows:
        raise InputError(f"{source}: no boxes in this file")
    if nan_lines and warn_nan:
        warnings.warn(ResultWarning(
            f"{source}:{nan_lines[0]}: {len(nan_lines)} line(s) with NaN values, scored as failed frames"))
    return _absurd_as_nan(np.asarray(rows, dtype=np.float64), source)


def _parse_line(line: str, number: int, source: str, values_per_line: int, allow_nan: bool) -> List[float]:
    """The values of one box line; anything but ``values_per_line`` finite numbers (or NaN, when
    allowed) is an InputError naming ``source:number``."""
    stripped = line.strip().strip("[]")
    if not stripped:
        raise InputError(f"{source}:{number}: blank line between boxes")
    fields = [f for f in _SEPARATORS.split(stripped) if f]
    if len(fields) != values_per_line:
        raise InputError(f"{source}:{number}: expected {values_per_line} numbers (x,y,w,h), "
                         f"got {len(fields)}: {line.strip()[:60]!r}")
    try:
        row = [float(f) for f in fields]
    except ValueError:
        raise InputError(f"{source}:{number}: not a number in {line.strip()[:60]!r}") from None
    if any(math.isinf(v) for v in row):
        raise InputError(f"{source}:{number}: infinite value in {line.strip()[:60]!r}")
    if not allow_nan and any(math.isnan(v) for v in row):
        raise InputError(f"{source}:{number}: NaN value in {line.strip()[:60]!r}")
    return row


ABSURD = 1e12


def _absurd_as_nan(boxes: np.ndarray, source: str) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        absurd = np.flatnonzero((np.abs(boxes) > ABSURD).any(axis=1))
    if not len(absurd):
        return boxes
    warnings.warn(ResultWarning(f"{source}:{absurd[0] + 1}: {len(absurd)} line(s) with values beyond +-{ABSURD:g}, "
                                "scored as failed frames"))
    boxes = boxes.copy()
    boxes[absurd] = np.nan
    return boxes


def _parse_fast(text: str, values_per_line: int) -> Optional[np.ndarray]:
    """numpy's C parser on well-formed text; None whenever anything is unusual (then parse line by line)."""
    normalized = text.strip()
    if "\n\n" in normalized or "\n\r\n" in normalized:  # loadtxt would skip a blank line
        return None
    if " " in normalized or "\t" in normalized:  # the regular expression is slow: only when needed
        normalized = _LINE_SEPARATORS.sub(",", normalized)
    if not normalized:
        return None
    try:
        array = np.loadtxt(io.StringIO(normalized), delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError:
        return None
    if array.shape[1] != values_per_line or np.isinf(array).any():
        return None
    return array


def read_boxes(path: Union[str, Path], expected_frames: Optional[int] = None,
               warn_nan: bool = True) -> np.ndarray:
    """Read a result or annotation file as an (N, 4) array; check N when ``expected_frames`` is given."""
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except OSError as error:
        raise InputError(f"{path}: cannot read ({error.strerror or error})") from None
    boxes = parse_boxes(text, str(path), warn_nan=warn_nan)
    if expected_frames is not None and len(boxes) != expected_frames:
        raise InputError(f"{path}: {len(boxes)} boxes but the ground truth has {expected_frames} frames")
    return boxes


def read_ground_truth(path: Union[str, Path]) -> np.ndarray:
    """An annotation file as (N, 4) float64 boxes, a box with w <= 0 or h <= 0 (the target
    absent) as a NaN row; no warning for NaN rows (absent targets are usual in annotations)."""
    boxes = read_boxes(path, warn_nan=False).copy()
    with np.errstate(invalid="ignore"):
        absent = ~((boxes[:, 2] > 0) & (boxes[:, 3] > 0))
    boxes[absent] = np.nan
    return boxes
