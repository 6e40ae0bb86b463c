"""Atomic writes: a result or checkpoint is either complete on disk or absent.

Each writer writes to a temporary file in the destination folder and renames it over the target
(``os.replace`` is atomic on POSIX and Windows within one file system), so an interrupted run
never leaves a truncated file that a later ``--resume`` would take as finished.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

from hift.errors import HiftError, InputError

_UMASK = os.umask(0)
os.umask(_UMASK)


def ensure_folder(folder: str | Path) -> Path:
    """Create ``folder`` (and its parents) if needed; a path that cannot be a folder is an InputError."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"{folder}: cannot create the output folder ({error.strerror or error})") from None
    return folder


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``."""
    path = Path(path)
    ensure_folder(path.parent)
    # keep the real suffix last: writers such as cv2.VideoWriter choose the format by it
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    except OSError as error:
        raise InputError(f"{path}: cannot write there ({error.strerror or error})") from None
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; results should get the usual mode
    try:
        yield tmp_path
        try:
            os.replace(tmp_path, path)
        except OSError as error:  # e.g. the target is a folder
            raise InputError(f"{path}: cannot write there ({error.strerror or error})") from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        try:
            tmp.write_text(text)
        except OSError as error:  # a full disk, a quota: the target is left as it was
            raise HiftError(f"{path}: cannot write ({error.strerror or error})") from None


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        try:
            tmp.write_bytes(data)
        except OSError as error:
            raise HiftError(f"{path}: cannot write ({error.strerror or error})") from None
