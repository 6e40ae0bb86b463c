"""Writing annotated videos (boxes drawn on the frames), atomically.

The video appears at its path only when :meth:`AnnotatedVideoWriter.close` commits it; until
then it is a hidden temporary file beside it, removed if the run fails (:meth:`discard`). A
failure (an unknown container, a full disk) leaves an existing file at the path untouched and
is reported with its cause.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Optional, Sequence, Union

import cv2
import numpy as np

from hift.errors import HiftError, InputError
from hift.io.atomic import atomic_path, check_writable, is_special_file
from hift.io.overlay import draw_box  # noqa: F401 (re-exported)

GREEN = (0, 255, 0)
WHITE = (255, 255, 255)
FOURCC = "mp4v"  # MPEG-4 Part 2: every OpenCV build with FFmpeg writes it, browsers do not play it
H264 = "avc1"  # preferred where the build has an H.264 encoder (the pip wheels have none)
H264_CONTAINERS = (".mp4", ".mov", ".mkv")
CONTAINERS_HINT = ".mp4, .avi, .mkv or .mov"
NO_H264_NOTE = ("this OpenCV build has no H.264 encoder, so the video is MPEG-4 Part 2 (mp4v), which most browsers "
                "do not play (VLC and ffmpeg do; `ffmpeg -i IN -c:v libx264 OUT.mp4` converts it)")


def _no_space(folder: Path) -> bool:
    try:
        info = os.statvfs(folder)
    except (OSError, AttributeError):
        return False
    return info.f_bavail * info.f_frsize < (1 << 16)


def _opens(folder: Path, suffix: str) -> bool:
    """Whether OpenCV opens a writer for a file with ``suffix`` in ``folder`` (a tiny probe)."""
    fd, probe = tempfile.mkstemp(prefix=".hift-probe.", suffix=suffix, dir=folder)
    os.close(fd)
    try:
        writer = cv2.VideoWriter(probe, cv2.VideoWriter_fourcc(*FOURCC), 30.0, (16, 16))
        opened = writer.isOpened()
        writer.release()
        return opened
    finally:
        if os.path.exists(probe):
            os.unlink(probe)


def _without_stderr(call):
    """Run ``call`` with the process's standard error closed: FFmpeg names every encoder it
    tried and failed on there, which is noise when the fallback works."""
    import sys

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        return call()
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        return call()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _declared_frames(path: Path) -> int:
    """The frame count a video file's header declares (-1: not readable as a video)."""
    if not path.is_file() or path.stat().st_size == 0:
        return -1
    capture = cv2.VideoCapture(str(path))
    try:
        return int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) if capture.isOpened() else -1
    finally:
        capture.release()


def _last_frame_decodes(path: Path, frames: int) -> bool:
    """Whether frame ``frames`` of the video at ``path`` decodes. A full disk cuts an AVI or MKV
    file short while its header still declares every frame; seeking to the last frame costs one
    group of pictures, and only where that fails are the frames counted from the start (a seek can
    miss in some containers)."""
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            return False
        if frames > 1:
            capture.set(cv2.CAP_PROP_POS_FRAMES, frames - 1)
        if capture.read()[0]:
            return True
    finally:
        capture.release()
    capture = cv2.VideoCapture(str(path))
    try:
        count = 0
        while count < frames and capture.grab():
            count += 1
        return count >= frames
    finally:
        capture.release()


def video_failure_reason(path: Union[str, Path]) -> str:
    """Why OpenCV cannot write a video at ``path``: an unknown container, no space, no access."""
    path = Path(path)
    folder = Path(os.path.realpath(path)).parent
    if _no_space(folder):
        return "no space left on the device"
    if not os.access(folder, os.W_OK):
        return f"the folder {folder} is not writable"
    try:
        if not _opens(folder, path.suffix or ".none"):
            if not path.suffix:
                return f"no file extension to choose the container by (use {CONTAINERS_HINT})"
            if _opens(folder, ".mp4"):
                return f"OpenCV cannot write a {path.suffix!r} video (use {CONTAINERS_HINT})"
            return f"OpenCV cannot write videos here (its build has no {FOURCC} encoder?)"
    except OSError as error:
        return "no space left on the device" if _no_space(folder) else (error.strerror or str(error))
    return "OpenCV could not open the video writer"


def check_video_path(path: Union[str, Path]) -> None:
    """Raise InputError now if a video cannot be written at ``path`` (before a long run starts)."""
    path = Path(path)
    check_writable(path, "--save-video")
    # a FIFO or a device is written in place: probe the container in a temporary folder instead
    folder = Path(tempfile.gettempdir()) if is_special_file(path) else Path(os.path.realpath(path)).parent
    try:
        opens = _opens(folder, path.suffix or ".none")
    except OSError:
        opens = False
    if not opens:
        raise InputError(f"{path}: cannot write a video there ({video_failure_reason(path)})")


class AnnotatedVideoWriter:
    """MP4 (mp4v) writer that appears at ``path`` only when closed (temporary file + rename).

    The size is taken from the first frame. ``close`` commits what was written (use ``with``:
    an exception inside the block discards the video instead); ``frames`` counts the frames written.
    """

    def __init__(self, path: Union[str, Path], fps: float = 30.0, tracker_label: str = "hift"):
        self.path = Path(path)
        self.fps = fps
        self.frames = 0
        self.tracker_label = tracker_label
        self.codec: Optional[str] = None  # the FOURCC written, once the first frame is
        self.codec_note = ""  # why it is not H.264, where it is not
        self._context = None
        self._tmp: Optional[Path] = None
        self._writer: Optional[cv2.VideoWriter] = None

    def _open(self, frame: np.ndarray) -> None:
        self._context = atomic_path(self.path)
        self._tmp = self._context.__enter__()
        size = (frame.shape[1], frame.shape[0])
        self._writer = None
        if self.path.suffix.lower() in H264_CONTAINERS:
            h264 = _without_stderr(lambda: cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*H264), self.fps, size))
            if h264.isOpened():
                self._writer, self.codec = h264, H264
            else:
                h264.release()
                self.codec_note = NO_H264_NOTE
        if self._writer is None:
            self._writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*FOURCC), self.fps, size)
            self.codec = FOURCC
        if not self._writer.isOpened():
            self._writer = None
            self._abandon()
            raise InputError(f"{self.path}: cannot write a video there ({video_failure_reason(self.path)})")

    def write(self, frame: np.ndarray, box: Optional[Sequence[float]] = None,
              ground_truth: Optional[Sequence[float]] = None, score: Optional[float] = None,
              score_map=None) -> None:
        """Add ``frame`` with the box and ground truth drawn (each where given), the score map as a
        heat map (where given), the frame number, the score and a legend
        (:func:`hift.io.overlay.render_view`)."""
        from hift.io.overlay import render_view

        if self._writer is None:
            self._open(frame)
        self._writer.write(render_view(frame, box, self.frames + 1, score, ground_truth=ground_truth,
                                       score_map=score_map, tracker_label=self.tracker_label))
        self.frames += 1

    def _abandon(self) -> None:
        """Leave the atomic context with an error: the temporary file goes, the target stays."""
        context, self._context = self._context, None
        if context is not None:
            try:
                context.__exit__(HiftError, HiftError("discarded"), None)
            except HiftError:
                pass

    def discard(self) -> None:
        """Drop the video: the temporary file is removed, an existing file at ``path`` kept."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        self._abandon()

    def close(self) -> None:
        """Commit the frames written so far (nothing written: nothing to commit). The file is read
        back first (its header, and its last frame decoded): OpenCV drops write errors, a full disk
        among them."""
        if self._writer is None:
            return
        self._writer.release()
        self._writer = None
        if self._tmp != self.path and not self._complete():
            reason = "no space left on the device" if _no_space(self._tmp.parent) else "OpenCV wrote an incomplete file"
            self._abandon()
            raise HiftError(f"{self.path}: the video could not be written ({reason}); an existing file there is "
                            "left as it was")
        context, self._context = self._context, None
        context.__exit__(None, None, None)

    def _complete(self) -> bool:
        """Whether the temporary file declares and holds every frame written (FFmpeg's complaints
        about a cut-off file are not shown: the error line says it)."""
        tmp = self._tmp
        return _declared_frames(tmp) == self.frames and _without_stderr(lambda: _last_frame_decodes(tmp, self.frames))

    def __enter__(self):
        return self

    def __exit__(self, kind, value, traceback):
        if kind is None:
            self.close()
        else:
            self.discard()
