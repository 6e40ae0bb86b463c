"""Paths that are neither plain files nor folders: symbolic links an output may not go through
(dangling ones, where writing would create folders wherever they point, and loops, which writing
would replace with a file), and FIFOs, devices or sockets given as a frame source."""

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


def special_source_error(path) -> InputError:
    """The error for a frame source that exists but is neither a file nor a folder: a FIFO (a named
    pipe, a process substitution ``<(...)``), a device or a socket. Frames are read by seeking in a
    file (a video's index, a folder's listing), which a pipe cannot do."""
    import stat

    mode = os.stat(path).st_mode
    kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode)
            else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "not a regular file")
    return InputError(f"{path}: is {kind}, not a video file, frame folder or image; write the video to a file "
                      "first, or give a stream URL (rtsp://, http://)")
