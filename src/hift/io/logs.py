"""Row logs (CSV files with a ``step`` column) cut back in place, without needing disk space.

A run that fails to save a checkpoint (a full disk) must not leave log rows of steps that no
checkpoint holds: :func:`truncate_rows_after` cuts the file at the first such row. Truncating
frees space and writes nothing, so it works on the full disk that made the save fail.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Optional


def _step(line: str, step_column: int) -> Optional[int]:
    try:
        return int(next(csv.reader([line]))[step_column])
    except (StopIteration, IndexError, ValueError):
        return None  # a row cut off by a kill


def truncate_rows_after(path: os.PathLike | str, step: int) -> int:
    """Cut the CSV log ``path`` before its first row whose ``step`` is past ``step`` (or unreadable);
    the header and the rows before stay byte for byte. Returns how many rows were cut."""
    path = Path(path)
    if not path.is_file():
        return 0
    with open(path, "rb") as stream:
        lines = stream.read().splitlines(keepends=True)
    if not lines:
        return 0
    header = next(csv.reader([lines[0].decode(errors="replace")]), [])
    if "step" not in header:
        return 0
    column, offset = header.index("step"), len(lines[0])
    for index, line in enumerate(lines[1:], start=1):
        found = _step(line.decode(errors="replace"), column)
        if found is None or found > step:
            os.truncate(path, offset)
            return len(lines) - index
        offset += len(line)
    return 0
