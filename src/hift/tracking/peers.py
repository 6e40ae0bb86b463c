"""OpenCV's trackers as peers, behind the two-method protocol of :mod:`hift.tracking.base`.

``csrt``, ``kcf``, ``mil`` and ``nano`` use OpenCV's current API (``cv2.Tracker*_create``);
``mosse``, ``medianflow``, ``tld`` and ``boosting`` exist only in ``cv2.legacy`` of
opencv-contrib. A peer missing from the installed OpenCV is an InputError saying which.

``nano`` is ``cv2.TrackerNano`` with NanoTrack's two ONNX files (backbone, neck/head). Their
folder comes from, in order: the explicit paths, ``$HIFT_NANOTRACK_DIR``, and
``<checkout>/../shared/peers/nanotrack_v2`` when present.

The current API takes integer boxes, so those peers start from the rounded box; when a peer
reports a lost target (``ok`` false, often with an all-zero box), the wrapper keeps the previous
box with score 0, so a result file never holds a made-up (0, 0, 0, 0) box.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence, Tuple, Union

import numpy as np

from hift.errors import HiftError, InputError
from hift.tracking.base import Box

#: peer name -> (module attribute path, uses the current integer-box API)
PEERS: Dict[str, Tuple[str, bool]] = {
    "csrt": ("TrackerCSRT_create", True),
    "kcf": ("TrackerKCF_create", True),
    "mil": ("TrackerMIL_create", True),
    "mosse": ("legacy.TrackerMOSSE_create", False),
    "medianflow": ("legacy.TrackerMedianFlow_create", False),
    "tld": ("legacy.TrackerTLD_create", False),
    "boosting": ("legacy.TrackerBoosting_create", False),
    "nano": ("TrackerNano_create", True),
}

NANO_BACKBONE = "nanotrack_backbone_sim.onnx"
NANO_NECKHEAD = "nanotrack_head_sim.onnx"
NANO_ENV = "HIFT_NANOTRACK_DIR"


def default_nanotrack_dir() -> Optional[Path]:
    """``$HIFT_NANOTRACK_DIR`` if set, else ``<checkout>/../shared/peers/nanotrack_v2`` if present."""
    env = os.environ.get(NANO_ENV)
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parents[3]  # src/hift/tracking/peers.py -> checkout
    candidate = checkout.parent / "shared" / "peers" / "nanotrack_v2"
    return candidate if candidate.is_dir() else None


def nanotrack_paths(backbone: Union[None, str, Path] = None,
                    neckhead: Union[None, str, Path] = None) -> Tuple[Path, Path]:
    """Resolve NanoTrack's ONNX files; missing files are an InputError naming the path."""
    folder = default_nanotrack_dir()
    if backbone is None or neckhead is None:
        if folder is None:
            raise InputError(
                f"nano needs NanoTrack ONNX files: give --nano-backbone and --nano-neckhead, or set ${NANO_ENV} "
                f"to a folder with {NANO_BACKBONE} and {NANO_NECKHEAD}")
        backbone = backbone or folder / NANO_BACKBONE
        neckhead = neckhead or folder / NANO_NECKHEAD
    backbone, neckhead = Path(backbone), Path(neckhead)
    for path in (backbone, neckhead):
        if not path.is_file():
            raise InputError(f"nano: no ONNX file {path}")
    return backbone, neckhead


def _factory(name: str) -> Callable:
    import cv2

    attribute, _ = PEERS[name]
    obj = cv2
    for part in attribute.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            where = "cv2." + attribute
            raise InputError(
                f"peer {name!r} needs {where}, which OpenCV {cv2.__version__} installed here lacks "
                "(it comes with opencv-contrib-python-headless)")
    return obj


def _quietly(call: Callable):
    """Run ``call`` with OpenCV's log level at ERROR, restoring the previous level after."""
    import cv2

    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging is None:
        return call()
    previous = logging.getLogLevel()
    logging.setLogLevel(logging.LOG_LEVEL_ERROR)
    try:
        return call()
    finally:
        logging.setLogLevel(previous)


def _cv_reason(error) -> str:
    """The last line of an OpenCV error (``... error: (-215:Assertion failed) ... in function 'x'``)."""
    lines = str(error).strip().splitlines()
    return lines[-1].strip()[:200] if lines else type(error).__name__


class OpenCVTracker:
    """One OpenCV tracker behind ``init(frame, box)`` / ``update(frame) -> (box, score)``."""

    def __init__(self, name: str, nano_backbone: Union[None, str, Path] = None,
                 nano_neckhead: Union[None, str, Path] = None):
        if name not in PEERS:
            raise InputError(f"unknown peer tracker {name!r} (known: {', '.join(PEERS)})")
        self.name = name
        self._create = _factory(name)
        self._integer_boxes = PEERS[name][1]
        self._nano = nanotrack_paths(nano_backbone, nano_neckhead) if name == "nano" else None
        self._tracker = None
        self._box: Box = (0.0, 0.0, 0.0, 0.0)

    def _new(self):
        if self._nano is None:
            return self._create()
        import cv2

        params = cv2.TrackerNano_Params()
        params.backbone = str(self._nano[0])
        params.neckhead = str(self._nano[1])
        try:
            # OpenCV 5 logs a harmless "targets not supported" warning per network; keep stderr clean
            return _quietly(lambda: self._create(params))
        except cv2.error as error:
            raise InputError(f"nano: OpenCV cannot load {self._nano[0]} / {self._nano[1]} "
                             f"({str(error).strip().splitlines()[-1]})") from None

    def init(self, frame: np.ndarray, box: Sequence[float]) -> None:
        """Start on ``box`` (x, y, w, h); a fresh OpenCV tracker each time (they do not re-init cleanly)."""
        import cv2

        x, y, w, h = (float(v) for v in box)
        if not (w > 0 and h > 0):
            raise InputError(f"{self.name}: cannot start on a box of size {w}x{h}")
        self._tracker = self._new()
        if self._integer_boxes:
            start = (int(round(x)), int(round(y)), max(1, int(round(w))), max(1, int(round(h))))
        else:
            start = (x, y, w, h)
        try:
            if self._nano is not None:
                _quietly(lambda: self._tracker.init(frame, start))
            else:
                self._tracker.init(frame, start)
        except cv2.error as error:
            raise HiftError(f"{self.name}: OpenCV failed in init ({_cv_reason(error)})") from None
        self._box = (x, y, w, h)

    def update(self, frame: np.ndarray) -> Tuple[Box, float]:
        """Next box and a score: OpenCV's tracking score where it computes one, else 1 (found) / 0 (lost)."""
        import cv2

        if self._tracker is None:
            raise InputError(f"{self.name}: update() before init()")
        try:
            ok, box = self._tracker.update(frame)
        except cv2.error as error:
            raise HiftError(f"{self.name}: OpenCV failed in update ({_cv_reason(error)})") from None
        if not ok:
            return self._box, 0.0
        self._box = tuple(float(v) for v in box)  # type: ignore[assignment]
        score = 1.0
        if hasattr(self._tracker, "getTrackingScore"):
            try:
                score = float(self._tracker.getTrackingScore())
            except Exception:  # some builds raise "not implemented" for some trackers
                score = 1.0
            if score < 0:  # -1: this tracker computes no score
                score = 1.0
        return self._box, score


def available_peers() -> Dict[str, bool]:
    """For each peer name: whether the installed OpenCV has it."""
    found = {}
    for name in PEERS:
        try:
            _factory(name)
            found[name] = True
        except InputError:
            found[name] = False
    return found


def create_peer(name: str, nano_backbone: Union[None, str, Path] = None,
                nano_neckhead: Union[None, str, Path] = None) -> OpenCVTracker:
    """The peer tracker ``name`` (one of :data:`PEERS`)."""
    return OpenCVTracker(name, nano_backbone, nano_neckhead)
