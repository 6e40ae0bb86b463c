"""Peer trackers behind the two-method protocol of :mod:`hift.tracking.base`, and the one list
of tracker names that ``hift test``, ``hift bench --peer`` and the docs use (:data:`TRACKERS`).

``csrt``, ``kcf``, ``mil``, ``nano`` and ``vit`` use OpenCV's current API (``cv2.Tracker*_create``);
``mosse``, ``medianflow``, ``tld`` and ``boosting`` exist only in ``cv2.legacy`` of
opencv-contrib. A peer missing from the installed OpenCV is an InputError saying which.
``nano3`` is NanoTrack v3 in this project's code (:mod:`hift.tracking.nanotrack_v3`).

Model files (each an option of :class:`PeerFiles`, else an environment variable):

- ``nano``: NanoTrack v2's two ONNX files for ``cv2.TrackerNano`` (``$HIFT_NANOTRACK_DIR``);
- ``nano3``: ``nanotrackv3_state_dict.pt`` (``$HIFT_NANOTRACK_V3_DIR``);
- ``vit``: ``vitTracker.onnx`` for ``cv2.TrackerVit`` (``$HIFT_VITTRACK_DIR``); see :mod:`hift.tracking.peer_files`.

The current API takes integer boxes, so those peers start from the rounded box; when a peer
reports a lost target (``ok`` false, often with an all-zero box), the wrapper keeps the previous
box, so a result file never holds a made-up (0, 0, 0, 0) box, with the peer's own tracking score
where it computes one, else 0.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np

from hift.errors import HiftError, InputError
from hift.tracking.base import Box
from hift.tracking.peer_files import (NANO3_BACKENDS, NANO3_ENV, NANO3_WEIGHTS, NANO_BACKBONE,  # noqa: F401 (re-exported)
                                      NANO_ENV, NANO_NECKHEAD, VIT_ENV, VIT_NET, PathLike, PeerFiles,
                                      default_nanotrack_dir, model_file, nanotrack_paths, vittrack_path)

#: every tracker name, with the line the help and the docs give it
TRACKERS: Dict[str, str] = {
    "hift": "this project's HiFT (the shipped model, or --weights)",
    "nano3": "NanoTrack v3, its authors' network and tracker (PyTorch or onnxruntime)",
    "nano": "NanoTrack v2, OpenCV's TrackerNano",
    "vit": "VitTrack, OpenCV's TrackerVit",
    "csrt": "OpenCV's CSRT",
    "kcf": "OpenCV's KCF",
    "mil": "OpenCV's MIL",
    "mosse": "OpenCV's MOSSE",
    "medianflow": "OpenCV's MedianFlow",
    "tld": "OpenCV's TLD",
    "boosting": "OpenCV's Boosting",
}
#: the trackers other than hift
PEER_NAMES: Tuple[str, ...] = tuple(name for name in TRACKERS if name != "hift")

#: OpenCV peer name -> (module attribute path, uses the current integer-box API)
PEERS: Dict[str, Tuple[str, bool]] = {
    "csrt": ("TrackerCSRT_create", True),
    "kcf": ("TrackerKCF_create", True),
    "mil": ("TrackerMIL_create", True),
    "mosse": ("legacy.TrackerMOSSE_create", False),
    "medianflow": ("legacy.TrackerMedianFlow_create", False),
    "tld": ("legacy.TrackerTLD_create", False),
    "boosting": ("legacy.TrackerBoosting_create", False),
    "nano": ("TrackerNano_create", True),
    "vit": ("TrackerVit_create", True),
}

#: (peer, model files) that ran once in this process (:meth:`OpenCVTracker._probe`)
_PROBED: set = set()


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

    def __init__(self, name: str, files: PeerFiles = PeerFiles()):
        if name not in PEERS:
            raise InputError(f"unknown OpenCV peer tracker {name!r} (known: {', '.join(PEERS)})")
        self.name = name
        self._create = _factory(name)
        self._integer_boxes = PEERS[name][1]
        self._model_files: Tuple[Path, ...] = ()
        self._options: Tuple[str, ...] = ()  # the option (or variable) that named each model file
        if name == "nano":
            self._model_files = nanotrack_paths(files.nano_backbone, files.nano_head, files.nano_dir)
            folder = "--nano-dir" if files.nano_dir else f"${NANO_ENV}"
            self._options = ("--nano-backbone" if files.nano_backbone else folder,
                             "--nano-head" if files.nano_head else folder)
        elif name == "vit":
            self._model_files = (vittrack_path(files.vit_dir),)
            self._options = ("--vit-dir" if files.vit_dir else f"${VIT_ENV}",)
        self._tracker = None
        self._box: Box = (0.0, 0.0, 0.0, 0.0)
        if self._model_files:
            self._probe()

    def _params(self):
        import cv2

        if self.name == "nano":
            params = cv2.TrackerNano_Params()
            params.backbone, params.neckhead = (str(path) for path in self._model_files)
        else:
            params = cv2.TrackerVit_Params()
            params.net = str(self._model_files[0])
        return params

    def _files_text(self) -> str:
        """The model files with what named each: ``--vit-dir v.onnx``, ``v.onnx (from $HIFT_VITTRACK_DIR)``."""
        return " and ".join(f"{path} (from {option})" if option.startswith("$") else f"{option} {path}"
                            for option, path in zip(self._options, self._model_files))

    def _new(self):
        if not self._model_files:
            return self._create()
        import cv2

        try:
            # OpenCV 5 logs a harmless "targets not supported" warning per network; keep stderr clean
            return _quietly(lambda: self._create(self._params()))
        except cv2.error as error:
            raise InputError(f"{self.name}: {self._files_text()}: OpenCV cannot load it "
                             f"({_cv_reason(error)})") from None

    def _probe(self) -> None:
        """Run the model once on a made-up frame (once per process and files): a file OpenCV
        cannot load, or a model of another network, fails when the tracker is built, naming the
        file, not at the first frame of a run."""
        import cv2

        key = (self.name, self._model_files)
        if key in _PROBED:
            return
        tracker = self._new()
        frame = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
        try:
            _quietly(lambda: tracker.init(frame, (140, 100, 40, 40)))
            _quietly(lambda: tracker.update(frame))
        except cv2.error as error:
            what = "NanoTrack v2's backbone and head" if self.name == "nano" else "VitTrack's model"
            raise InputError(f"{self.name}: {self._files_text()}: not {what} (OpenCV cannot run it: "
                             f"{_cv_reason(error)})") from None
        _PROBED.add(key)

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
            if self._model_files:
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
        score = self._tracking_score()
        if not ok:
            return self._box, 0.0 if score is None else score
        self._box = tuple(float(v) for v in box)  # type: ignore[assignment]
        return self._box, 1.0 if score is None else score

    def _tracking_score(self) -> Optional[float]:
        """OpenCV's tracking score of the last update, None where the tracker computes none."""
        if not hasattr(self._tracker, "getTrackingScore"):
            return None
        try:
            score = float(self._tracker.getTrackingScore())
        except Exception:  # some builds raise "not implemented" for some trackers
            return None
        return None if score < 0 else score  # -1: this tracker computes no score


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


def create_peer(name: str, files: PeerFiles = PeerFiles(), threads: Optional[int] = None):
    """The peer tracker ``name`` (one of :data:`PEER_NAMES`) with its model files from ``files``;
    ``threads`` is for the nano3 onnxruntime backend (default: PyTorch's thread count)."""
    if name == "nano3":
        from hift.tracking.nanotrack_v3 import NanoTrackV3Tracker

        return NanoTrackV3Tracker(files.nano3_dir, files.nano3_backend, threads=threads)
    if name not in PEERS:
        raise InputError(f"unknown peer tracker {name!r} (known: {', '.join(PEER_NAMES)})")
    return OpenCVTracker(name, files)
