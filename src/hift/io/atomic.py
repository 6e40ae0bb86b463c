"""Atomic writes: a result or checkpoint is either complete on disk or absent.

Each writer writes to a temporary file in the destination folder and renames it over the target
(``os.replace`` is atomic on POSIX and Windows within one file system), so an interrupted run
never leaves a truncated file that a later ``--resume`` would take as finished.

Only regular files (and paths that do not exist yet) are written that way. A FIFO, a character
device (``/dev/null``), ``/dev/stdout``, a process substitution ``>(cmd)`` or a socket is written
straight into: renaming a file over it would take it away from whoever reads it. A symbolic link
to a regular file is followed, the link kept, the file it points to replaced. ``-`` is standard
output (:func:`write_text_atomic` only).
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import socket
import stat
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator, List, Optional

from hift.errors import HiftError, InputError
from hift.io.special import refuse_broken_links

STDOUT = "-"
# a temporary file names its writer (host and process) so that a cleanup by another process
# removes only what a dead writer left; one of another host, or unnamed, only once this old
STALE_AFTER_S = 3600.0
_HOST = re.sub(r"[^A-Za-z0-9_.]", "_", socket.gethostname()) or "host"
_UMASK = os.umask(0)
os.umask(_UMASK)


def ensure_folder(folder: str | Path) -> Path:
    """Create ``folder`` (and its parents) if needed; a path that cannot be a folder is an InputError."""
    folder = Path(folder)
    refuse_broken_links(folder, "output folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"{folder}: cannot create the output folder ({error.strerror or error})") from None
    return folder


def is_stdout(path) -> bool:
    """Whether an output argument names standard output (``-``)."""
    return path is not None and str(path) == STDOUT


def is_standard_output(path) -> bool:
    """Whether an output argument is standard output: ``-``, or a path to the very file, pipe or
    terminal that standard output is (``/dev/stdout``, ``/proc/self/fd/1``)."""
    if path is None:
        return False
    if is_stdout(path):
        return True
    try:
        return os.path.samestat(os.stat(path), os.fstat(sys.stdout.fileno()))
    except (OSError, ValueError, AttributeError):  # no such path; stdout replaced by an object without a file
        return False


def _existing_special(path: Path) -> Optional[os.stat_result]:
    """The stat of ``path`` (links followed) when it exists and is neither a regular file nor a
    folder: a FIFO, a device, a socket, ``/dev/stdout``. None otherwise."""
    try:
        info = os.stat(path)
    except OSError:
        return None
    if stat.S_ISREG(info.st_mode) or stat.S_ISDIR(info.st_mode):
        return None
    return info


def is_special_file(path: str | Path) -> bool:
    """Whether ``path`` exists as something other than a regular file or a folder."""
    return _existing_special(Path(path)) is not None


def _target(path: Path) -> Path:
    """The file to replace: a symbolic link is followed (the link stays, its file is replaced);
    a dangling or looping link is refused, never followed to create folders."""
    refuse_broken_links(path)
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def _reason(error: OSError) -> str:
    if error.errno == errno.ENOSPC:
        return "no space left on the device"
    if error.errno == errno.EDQUOT:
        return "disk quota exceeded"
    return error.strerror or str(error)


def check_writable(path: str | Path, what: str = "output") -> None:
    """Raise InputError now, before a long run, if ``path`` cannot be written: a folder, a
    read-only or uncreatable folder, a file without write permission."""
    if is_stdout(path):
        return
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a file ({what})")
    if is_special_file(path):
        if not os.access(path, os.W_OK):
            raise InputError(f"{path}: cannot write there ({what}: permission denied)")
        return
    target = _target(path)
    folder = target.parent
    if not folder.exists():
        ensure_folder(folder)
    if not folder.is_dir():
        raise InputError(f"{path}: {folder} is not a folder ({what})")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{path}: cannot write there ({what}: the folder {folder} is not writable)")
    # permission bits do not tell everything (root, /proc, read-only mounts): make the temporary
    # file the atomic write will make, and remove it again
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{target.stem}.probe-", dir=folder)
    except OSError as error:
        raise InputError(f"{path}: cannot write there ({what}: {_reason(error)})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``.

    When ``path`` is a FIFO, a device or another special file, ``path`` itself is yielded and
    written in place. On an exception the temporary file is removed and ``path`` left untouched.
    """
    path = Path(path)
    if is_special_file(path):
        yield path
        return
    target = _target(path)
    ensure_folder(target.parent)
    # keep the real suffix last: writers such as cv2.VideoWriter choose the format by it
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.stem}.{_HOST}-{os.getpid()}-", suffix=f".tmp{target.suffix}",
                                   dir=target.parent)
    except OSError as error:
        raise InputError(f"{path}: cannot write there ({_reason(error)})") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; results should get the usual mode
        yield tmp_path
        try:
            os.replace(tmp_path, target)
        except OSError as error:  # e.g. the target is a folder
            raise InputError(f"{path}: cannot write there ({_reason(error)})") from None
    finally:
        with contextlib.suppress(OSError):
            tmp_path.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it exists, owned by someone else
        return True
    return True


def stale_temporaries(folder: str | Path, stem: Optional[str] = None, now: Optional[float] = None) -> List[Path]:
    """Temporary files of :func:`atomic_path` in ``folder`` (for targets named ``stem``.*, or all)
    that no write is still using: their process is gone (same host), or they are older than
    :data:`STALE_AFTER_S` (another host, or a name without a writer)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stems = re.escape(stem) if stem is not None else r".+?"
    pattern = re.compile(rf"^\.(?:{stems})\.(?:(?P<host>[A-Za-z0-9_.]+)-(?P<pid>\d+)-)?[A-Za-z0-9_]{{8}}\.tmp(?:\.[^.]*)?$")
    now = time.time() if now is None else now
    stale = []
    for path in folder.iterdir():
        match = pattern.match(path.name)
        if not match or not path.is_file():
            continue
        if match.group("pid") and match.group("host") == _HOST:
            if not _alive(int(match.group("pid"))):
                stale.append(path)
            continue
        try:
            age = now - path.stat().st_mtime
        except OSError:
            continue
        if age > STALE_AFTER_S:
            stale.append(path)
    return sorted(stale)


def remove_stale_temporaries(folder: str | Path, stem: Optional[str] = None) -> List[Path]:
    """Remove :func:`stale_temporaries`; returns what was removed."""
    removed = []
    for path in stale_temporaries(folder, stem):
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
            removed.append(path)
    return removed


def _write_in_place(path: Path, data: bytes) -> None:
    try:
        with open(path, "wb") as stream:
            stream.write(data)
    except OSError as error:
        raise HiftError(f"{path}: cannot write ({_reason(error)})") from None


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (special files: straight into them)."""
    path = Path(path)
    if is_special_file(path):
        _write_in_place(path, data)
        return
    with atomic_path(path) as tmp:
        try:
            tmp.write_bytes(data)
        except OSError as error:  # a full disk, a quota: the target is left as it was
            raise HiftError(f"{path}: cannot write ({_reason(error)})") from None


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically; ``-`` writes it to standard output."""
    if is_stdout(path):
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    write_bytes_atomic(path, text.encode())
