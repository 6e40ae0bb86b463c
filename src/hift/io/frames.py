"""Reading frames: image files, folders of frames, videos and cameras, all as BGR uint8.

Every frame is converted to what the tracker expects (H, W, 3) ``uint8`` BGR: grayscale is
replicated, an alpha channel dropped, 16-bit images scaled down by 257 (65535 -> 255).
"""

from __future__ import annotations

import os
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
        image = (image.astype(np.uint32) // 257).astype(np.uint8)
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
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise FrameError(f"{path}: frame does not decode as an image")
    return to_bgr_uint8(image)


def list_frames(folder: Union[str, Path]) -> List[Path]:
    """Image files of ``folder`` sorted by file name; an empty folder is an InputError."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise InputError(f"{folder}: no frames ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    return files


STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "http", "https", "udp", "tcp")


def is_stream_url(text: str) -> bool:
    """Whether ``text`` names a network stream (``rtsp://...``, ``http://...``)."""
    scheme, sep, _ = str(text).partition("://")
    return bool(sep) and scheme.lower() in STREAM_SCHEMES


def frames_folder(folder: Path) -> Path:
    """``folder``, or its ``img/`` when the frames are there (the benchmarks' sequence layout)."""
    inner = folder / "img"
    has_frames = any(p.suffix.lower() in IMAGE_SUFFIXES for p in folder.iterdir() if p.is_file())
    return inner if not has_frames and inner.is_dir() else folder


class FrameSource:
    """Frames of a video file, a folder of images, one image, a camera index or a stream URL, in order.

    Iterating yields ``(index, frame)``. ``names[i]`` says where frame i came from, for messages.
    After iterating, ``warning`` says why fewer frames came than the video's container declared
    (a truncated file), or is empty.
    """

    def __init__(self, source: Union[str, Path, int]):
        self.source = source
        self.files: Optional[List[Path]] = None
        self.capture = None
        self.warning = ""
        self._first = None
        text = str(source)
        if isinstance(source, int) or text.isdigit():
            self.kind = "camera"
            self.capture = cv2.VideoCapture(int(text))
            if not self.capture.isOpened():
                raise InputError(f"camera {text}: cannot be opened")
        elif is_stream_url(text):
            self.kind = "stream"
            self.capture = cv2.VideoCapture(text)
            if not self.capture.isOpened():
                raise InputError(f"{text}: the stream cannot be opened (address, network, or an OpenCV build "
                                 "without FFmpeg?)")
        else:
            self._open_path(Path(text))

    def _open_path(self, path: Path) -> None:
        """A folder of frames, one image or a video file; anything else is an InputError."""
        if path.is_dir():
            self.kind = "folder"
            self.files = list_frames(frames_folder(path))
            return
        if not path.is_file():  # a FIFO, a device, a socket is said as such (hift.io.special)
            raise special_source_error(path) if os.path.exists(path) else InputError(f"{path}: no such file or folder")
        if path.suffix.lower() in IMAGE_SUFFIXES:
            self.kind = "image"
            self.files = [path]
            return
        self.kind = "video"
        self.capture = cv2.VideoCapture(str(path))
        ok = self.capture.isOpened()
        if ok:  # decode the first frame now, to refuse a file that is no video; kept for iteration
            ok, self._first = self.capture.read()
        if not ok:
            raise InputError(f"{path}: not a readable video")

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
        index = 0
        while True:
            if self._first is not None:
                frame, self._first = self._first, None
            else:
                ok, frame = self.capture.read()
                if not ok:
                    break
            yield index, to_bgr_uint8(frame)
            index += 1
        if self.kind == "video" and declared and index < declared:
            self.warning = (f"{self.source}: the video declares {declared} frames but only {index} decode "
                            "(a truncated or damaged file?); tracked those")

    def close(self) -> None:
        if self.capture is not None:
            self.capture.release()
