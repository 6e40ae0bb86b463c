"""Symbolic links an output may not go through: dangling ones (writing would create folders
wherever they point) and loops (writing would replace the link with a file)."""

from __future__ import annotations

import errno
import os
from pathlib import Path

from hift.errors import InputError


def refuse_broken_links(path, what: str = "output") -> None:
    """InputError when ``path`` or a folder above it is a dangling or looping symbolic link:
    writing there would create folders wherever the link points, or replace the link."""
    current = Path(os.path.abspath(path))
    for candidate in (current, *current.parents):
        if not os.path.islink(candidate):
            continue
        try:
            os.stat(candidate)
        except OSError as error:
            link = "is a symbolic link" if candidate == current else f"lies under {candidate}, a symbolic link"
            if error.errno == errno.ELOOP:
                raise InputError(f"{what} {path}: {link} that loops; remove it or give another path") from None
            raise InputError(f"{what} {path}: {link} to {os.readlink(candidate)}, which does not exist; hift does "
                             "not follow it to create files or folders") from None
