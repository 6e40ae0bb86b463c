"""Reading frames: image files, folders of frames, videos and cameras, all as BGR uint8.

Every frame is converted to what the tracker expects (H, W, 3) ``uint8`` BGR: grayscale is
replicated, an alpha channel dropped, 16-bit images scaled down by 257 (65535 -> 255). Image
files are turned as their EXIF orientation says, as image viewers (and ``cv2.imread``) show them,
so that ``--init`` is in the coordinates the user sees.
"""

from __future__ import annotations

import difflib
import os
import re
from pathlib import Path
from typing import Iterator, List, Optional, Union

import cv2
import numpy as np

from hift.errors import FrameError, InputError
from hift.io.special import special_source_error

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


def to_bgr_uint8(image: np.ndarray) -> np.ndarray:
    """Convert a decoded image (gray, BGR, BGRA; 8 or 16 bit, or float 0..1) to BGR uint8."""
    if image.dtype == np.uint16:
        image = (image // 257).astype(np.uint8)  # in uint16: no 4-byte copy of a 4000x3000 frame
    elif image.dtype in (np.float32, np.float64):
        image = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise FrameError(f"unsupported pixel type {image.dtype}")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2BGR)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    elif not (image.ndim == 3 and image.shape[2] == 3):
        raise FrameError(f"unsupported image shape {image.shape}")
    return np.ascontiguousarray(image)


def as_bgr(frame: np.ndarray) -> np.ndarray:
    """``frame`` itself when it is BGR uint8 (H, W, 3) already, else :func:`to_bgr_uint8` of it:
    what the trackers apply to every frame they are given."""
    if frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8:
        return frame
    return to_bgr_uint8(frame)


def read_image(path: Union[str, Path]) -> np.ndarray:
    """Read one image file as BGR uint8; a file that will not decode raises FrameError."""
    path = Path(path)
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise FrameError(f"{path}: no such frame file")
    # not IMREAD_UNCHANGED, which ignores the EXIF orientation (a phone's portrait JPEG would come
    # out on its side); these flags keep the depth and gray, drop alpha and CMYK like imread does
    image = cv2.imdecode(data, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR) if data.size else None
    if image is None:
        raise FrameError(f"{path}: frame does not decode as an image")
    return to_bgr_uint8(image)


_DIGITS = re.compile(r"(\d+)", re.ASCII)


def natural_key(name: str) -> list:
    """Sort key of a file name as file browsers order them: runs of digits by their value (2.jpg
    before 10.jpg, where plain string order puts 10.jpg first), letters case-blind."""
    return [int(part) if i % 2 else part.casefold() for i, part in enumerate(_DIGITS.split(name))]


def is_frame_file(path: Path) -> bool:
    """Whether ``path`` is an image file that counts as a frame."""
    # hidden files are skipped: macOS leaves ._0001.jpg beside 0001.jpg (not an image, sorted first)
    return path.suffix.lower() in IMAGE_SUFFIXES and not path.name.startswith(".") and path.is_file()


def frames_in_order(paths) -> List[Path]:
    """The frame files among ``paths`` (hidden ones skipped) in :func:`natural_key` order."""
    return [path for _, _, path in sorted((natural_key(p.stem), p.name, p) for p in paths if is_frame_file(p))]


def list_frames(folder: Union[str, Path]) -> List[Path]:
    """Image files of ``folder`` (hidden ones skipped) in :func:`natural_key` order; an empty
    folder, or two files for one frame (``1.jpg`` and ``01.png``), is an InputError."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    files = frames_in_order(folder.iterdir())
    if not files:
        raise InputError(f"{folder}: no frames ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    for path, following in zip(files, files[1:]):
        if natural_key(path.stem) == natural_key(following.stem):  # both would be tracked, doubling a frame
            raise InputError(f"{folder}: {path.name} and {following.name} are the same frame by name; keep one of them")
    return files


STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "http", "https", "udp", "tcp")
STREAM_TIMEOUT_S = 10.0  # a stream that does not answer (open) or stops sending (read) for this long ends
MAX_BAD_VIDEO_FRAMES = 25  # failed reads in a row after which a video counts as cut off there
_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]+):/")  # two letters at least: C:/ is a Windows drive


def is_stream_url(text: str) -> bool:
    """Whether ``text`` names a network stream (``rtsp://...``, ``http://...``)."""
    scheme, sep, _ = str(text).partition("://")
    return bool(sep) and scheme.lower() in STREAM_SCHEMES


def frames_folder(folder: Path) -> Path:
    """``folder``, or its ``img/`` when the frames are there (the benchmarks' sequence layout)."""
    inner = folder / "img"
    has_frames = any(is_frame_file(p) for p in folder.iterdir())
    return inner if not has_frames and inner.is_dir() else folder


def _open_stream(url: str):
    """A capture of ``url`` that gives up after STREAM_TIMEOUT_S without an answer (open) or a
    frame (read); OpenCV's own default is 30 s, long enough to look like a hang."""
    milliseconds = int(STREAM_TIMEOUT_S * 1000)
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, milliseconds, cv2.CAP_PROP_READ_TIMEOUT_MSEC, milliseconds]
    backend = cv2.CAP_FFMPEG if cv2.videoio_registry.hasBackend(cv2.CAP_FFMPEG) else cv2.CAP_ANY
    return cv2.VideoCapture(url, backend, params)


def _refuse_url_like(text: str) -> None:
    """An InputError for a source that is written as a URL but is no stream hift reads (``rstp://``,
    ``file://``) and no existing path: said as such, not as a missing file named ``rstp:/host``."""
    match = _SCHEME.match(text)
    if match is None or os.path.lexists(text):
        return
    scheme = match.group(1).lower()
    if scheme == "file":
        raise InputError(f"{text}: give the file's path itself, not a file:// URL")
    close = difflib.get_close_matches(scheme, STREAM_SCHEMES, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]}://?" if close else ""
    raise InputError(f"{text}: not a stream URL hift reads ({', '.join(s + '://' for s in STREAM_SCHEMES)}) nor an "
                     f"existing file{hint}")


def missing_source_error(text: str) -> InputError:
    """The error for a source path that does not exist, naming it as typed (not as ``Path``
    rewrites it), and saying so when only stray spaces around it make it missing."""
    if text != text.strip() and os.path.lexists(text.strip()):
        return InputError(f"{text!r}: no such file or folder ({text.strip()!r}, without the spaces, exists)")
    return InputError(f"{text}: no such file or folder")


class FrameSource:
    """Frames of a video file, a folder of images, one image, a camera index or a stream URL, in order.

    Iterating yields ``(index, frame)``. ``names[i]`` says where frame i came from, for messages.
    After iterating, ``warning`` says why fewer frames came than the video's container declared
    (a truncated file) or why a camera or stream stopped, or is empty.
    """

    def __init__(self, source: Union[str, Path, int]):
        self.source = source
        self.files: Optional[List[Path]] = None
        self.capture = None
        self.warning = ""
        self._first = None
        text = str(source)
        if isinstance(source, int) or (text.isascii() and text.isdigit()):  # not "²", which int() refuses
            if not isinstance(source, int) and os.path.lexists(text):
                raise InputError(f"{text}: is both a camera index and a file or folder here; give ./{text} for "
                                 "the file or folder")
            self.kind = "camera"
            self.capture = cv2.VideoCapture(int(text))
            if not self.capture.isOpened():
                raise InputError(f"camera {text}: cannot be opened")
        elif is_stream_url(text):
            self.kind = "stream"
            self.capture = _open_stream(text)
            if not self.capture.isOpened():
                raise InputError(f"{text}: the stream cannot be opened (a wrong address or port, the network, no "
                                 f"answer within {STREAM_TIMEOUT_S:g} s, or an OpenCV build without FFmpeg?)")
        else:
            _refuse_url_like(text)
            self._open_path(Path(text))

    def _open_path(self, path: Path) -> None:
        """A folder of frames, one image or a video file; anything else is an InputError."""
        if path.is_dir():
            self.kind = "folder"
            self.files = list_frames(frames_folder(path))
            return
        if not path.is_file():  # a FIFO, a device, a socket is said as such (hift.io.special)
            raise special_source_error(path) if os.path.exists(path) else missing_source_error(str(self.source))
        if path.suffix.lower() in IMAGE_SUFFIXES:
            self.kind = "image"
            self.files = [path]
            return
        self.kind = "video"
        self.capture = cv2.VideoCapture(str(path))
        ok = self.capture.isOpened()
        if not ok:
            raise InputError(f"{path}: not a readable video")
        ok, self._first = self.capture.read()  # decoded now, to refuse a file that is no video; kept for iteration
        if not ok:  # it opened: a video whose first frame is damaged, or a container with no frames
            raise InputError(f"{path}: the first frame of this video does not decode (a damaged file?); it is the "
                             "frame --init is given on")

    def __len__(self) -> int:
        if self.files is not None:
            return len(self.files)
        if self.kind == "video":
            return max(int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
        return 0  # camera, stream: unknown

    @property
    def fps(self) -> float:
        if self.capture is not None:
            fps = self.capture.get(cv2.CAP_PROP_FPS)
            if fps and fps > 0:
                return float(fps)
        return 30.0

    def name(self, index: int) -> str:
        if self.files is not None:
            return str(self.files[index])
        return f"{self.source} frame {index}"

    def __iter__(self) -> Iterator:
        """Yield ``(index, frame)``; a frame that fails to decode is yielded as its FrameError
        (folders only: a video stream ends at the first frame it cannot decode)."""
        if self.files is not None:
            for index, path in enumerate(self.files):
                try:
                    yield index, read_image(path)
                except FrameError as error:
                    error.index = index
                    yield index, error
            return
        declared = len(self)
        index = good = 0  # the next frame's index; the number of frames up to the last that decoded
        while True:
            if self._first is not None:
                ok, frame, self._first = True, self._first, None
            else:
                ok, frame = self.capture.read()
            if ok:
                for bad in range(good, index):  # damaged frames between two that decode
                    yield bad, FrameError(f"{self.name(bad)}: frame does not decode", bad)
                yield index, to_bgr_uint8(frame)
                index = good = index + 1
                continue
            # FFmpeg goes on after a damaged frame: read on while the video declares more frames,
            # so that the later frames keep their numbers (and --skip-bad-frames its alignment)
            if self.kind == "video" and index + 1 < declared and index - good < MAX_BAD_VIDEO_FRAMES:
                index += 1
                continue
            break
        if self.kind == "video" and declared and good < declared:
            self.warning = (f"{self.source}: the video declares {declared} frames but only {good} decode "
                            "(a truncated or damaged file?); tracked those")
        elif self.kind in ("camera", "stream"):  # else a camera unplugged, a dropped stream end as "finished"
            what = f"camera {self.source}" if self.kind == "camera" else str(self.source)
            self.warning = (f"{what}: no more frames after {good} (the {self.kind} ended, or sent nothing for "
                            f"{STREAM_TIMEOUT_S:g} s)" if self.kind == "stream" else
                            f"{what}: no more frames after {good} (disconnected?)")

    def close(self) -> None:
        if self.capture is not None:
            self.capture.release()
