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


def _folder_sibling(target: Path, suffix: str) -> Path:
    """A name for a new folder beside ``target`` that names its writer (host and process), so that a
    later writer can tell a dead writer's leftovers: ``.<name>.<host>-<pid>-<random><suffix>``."""
    import secrets

    return target.parent / f".{target.name}.{_HOST}-{os.getpid()}-{secrets.token_hex(4)}{suffix}"


def stale_temporary_folders(target: str | Path) -> List[Path]:
    """Staging or set-aside folders :func:`atomic_folder` left beside ``target`` when its process
    was killed (same host, that process gone); another host's are never taken."""
    target = Path(target)
    if not target.parent.is_dir():
        return []
    pattern = re.compile(rf"^\.{re.escape(target.name)}\.{re.escape(_HOST)}-(?P<pid>\d+)-[0-9a-f]{{8}}\.(?:tmp|old)$")
    stale = []
    for path in target.parent.iterdir():
        match = pattern.match(path.name)
        if match and path.is_dir() and not path.is_symlink() and not _alive(int(match.group("pid"))):
            stale.append(path)
    return sorted(stale)


def _holds_current_folder(target: Path) -> bool:
    try:
        current = os.path.realpath(os.getcwd())
    except OSError:  # the current folder was removed
        return False
    return current == str(target) or current.startswith(str(target).rstrip(os.sep) + os.sep)


def _remove_folder(folder: Path) -> None:
    import shutil

    shutil.rmtree(folder, ignore_errors=True)


@contextlib.contextmanager
def atomic_folder(path: str | Path) -> Iterator[Path]:
    """Yield a new empty folder beside ``path``; when the block succeeds it takes ``path``'s place
    whole (renamed there; an existing folder ``path`` is first renamed aside, then removed).

    A failure or an interrupt (KeyboardInterrupt included) anywhere removes the new folder and leaves
    ``path`` as it was, so a reader meets the old folder or the new one, never a mix of both. Deciding
    whether an existing folder may be replaced is the caller's: this replaces whatever folder is
    there. A symbolic link to a folder is followed (the link stays). The new folder gets the old
    one's permissions, or the usual ones. Folders a killed writer left beside ``path`` are removed.
    """
    path = Path(path)
    target = Path(os.path.realpath(_target(path)))
    if os.path.lexists(target) and not target.is_dir():
        raise InputError(f"{path}: is not a folder")
    if _holds_current_folder(target):
        raise InputError(f"{path}: holds the current folder, which replacing it would remove; run from elsewhere")
    ensure_folder(target.parent)
    for leftover in stale_temporary_folders(target):
        _remove_folder(leftover)
    staging = _folder_sibling(target, ".tmp")
    try:
        staging.mkdir()
    except OSError as error:
        raise InputError(f"{path}: cannot make its new folder beside it in {target.parent} ({_reason(error)})") from None
    try:
        os.chmod(staging, stat.S_IMODE(os.stat(target).st_mode) if target.is_dir() else 0o777 & ~_UMASK)
        yield staging
        _swap_folder(staging, target, path)
    finally:
        if staging.exists():
            _remove_folder(staging)


def _swap_folder(staging: Path, target: Path, path: Path) -> None:
    """Rename ``staging`` to ``target``, an existing ``target`` renamed aside first and removed after;
    put back where the rename fails or is interrupted."""
    if not os.path.lexists(target):
        try:
            os.rename(staging, target)
        except OSError as error:
            raise InputError(f"{path}: cannot write there ({_reason(error)})") from None
        return
    aside = _folder_sibling(target, ".old")
    try:
        os.rename(target, aside)
        os.rename(staging, target)
    except BaseException as error:
        # the state on disk, not how far the code got, says whether the old folder must come back
        if not os.path.lexists(target) and os.path.isdir(aside):
            os.rename(aside, target)
        if isinstance(error, OSError):
            raise InputError(f"{path}: cannot replace the folder ({_reason(error)})") from None
        raise
    _remove_folder(aside)
