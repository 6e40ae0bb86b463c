"""NanoTrack v3 as a peer tracker: its authors' network behind ``init`` / ``update -> (box, score)``.

The tracker follows the authors' published settings (``configv3.yaml`` of HonglinChu/SiamTrackers,
a pysot-style NanoTracker): a 127 x 127 template with context 0.5 and a 255 x 255 search crop
(padded with the first frame's channel average), a 15 x 15 output whose cell j sits at crop pixel
16 j + 15, a Hanning window of influence 0.455, the scale/ratio penalty with k = 0.138, the size
smoothed by lr x penalty x score with lr = 0.348, and the box clipped to the image with sides of at
least 10 pixels. The reported score is the chosen cell's foreground probability.

The network is :func:`hift.models.nanotrack.nanotrack_v3_from_state` on the weights file
``nanotrackv3_state_dict.pt``. With ``backend="onnxruntime"`` the search crop runs through the
authors' fixed-size ONNX graphs (``nanotrack_backbone.onnx`` 1x3x255x255 and
``nanotrack_head.onnx``) beside the weights file; the 127 template, which the backbone graph does
not take, goes through the PyTorch trunk once per ``init``. As in the authors' tracker and their
ONNX pair, the trunk's output feeds the head directly; the file's neck is left out (it was never
trained: its BatchNorm has seen no batch).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

from hift.errors import InputError
from hift.io.frames import as_bgr
from hift.tracking.backend import Prediction, TrackerBackend, as_numpy_levels
from hift.tracking.base import Box
from hift.tracking.crop import context_size, crop_patch, patch_to_tensor_layout
from hift.tracking.device import resolve_device
from hift.tracking.peer_files import NANO3_BACKENDS as BACKENDS
from hift.tracking.peer_files import NANO3_ENV, NANO3_WEIGHTS, model_file
from hift.tracking.scoring import best_cell, cosine_window, smoothed_step, softmax_foreground

EXEMPLAR_SIZE = 127
INSTANCE_SIZE = 255
OUTPUT_SIZE = 15
STRIDE = 16
CONTEXT_AMOUNT = 0.5
WINDOW_INFLUENCE = 0.455
PENALTY_K = 0.138
LR = 0.348
MIN_SIZE = 10

BACKBONE_ONNX = "nanotrack_backbone.onnx"
HEAD_ONNX = "nanotrack_head.onnx"


def cell_offsets(size: int = OUTPUT_SIZE) -> np.ndarray:
    """Offset of each output cell from the search crop's centre, in crop pixels, along one axis.

    Cell j sits at crop pixel 16 j + 15; the crop's centre is pixel (255 - 1) / 2 = 127 = 16 x 7 + 15.
    """
    return STRIDE * (np.arange(size, dtype=np.float64) - (size // 2))


def decode_boxes(distances: np.ndarray) -> np.ndarray:
    """(4, H, W) distances (left, top, right, bottom) -> (4, H*W) boxes (cx, cy, w, h), the centre
    as an offset from the crop's centre, all in crop pixels; cells row by row."""
    height, width = distances.shape[-2:]
    ys, xs = np.meshgrid(cell_offsets(height), cell_offsets(width), indexing="ij")
    left, top, right, bottom = np.asarray(distances, dtype=np.float64).reshape(4, -1)
    x1, y1 = xs.reshape(-1) - left, ys.reshape(-1) - top
    x2, y2 = xs.reshape(-1) + right, ys.reshape(-1) + bottom
    return np.stack([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1])


class NanoTrackBackend(TrackerBackend):
    """The network in PyTorch behind the backend contract: template features once, then class
    logits (``cls1``, (2, 15, 15)) and distances (``loc``, (4, 15, 15)) per search crop; NanoTrack
    has one classification branch, so ``cls2`` is empty (0, 15, 15)."""

    name = "torch"
    feature_stride = STRIDE

    def __init__(self, model, device: str = "cpu"):
        import torch

        self.torch = torch
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.template_features = None

    def _tensor(self, patch: np.ndarray):
        return self.torch.from_numpy(patch_to_tensor_layout(patch)).to(self.device)

    def _trunk(self, patch: np.ndarray):
        return self.model.features(self._tensor(patch))  # the trunk only (see hift.models.nanotrack)

    def template(self, patch: np.ndarray) -> List[np.ndarray]:
        with self.torch.inference_mode():
            return as_numpy_levels([self._trunk(patch)])

    def set_template(self, features: Sequence[np.ndarray]) -> None:
        self.template_features = self.torch.as_tensor(np.asarray(features[0], dtype=np.float32)).to(self.device)

    def predict(self, search_patch: np.ndarray, with_features: bool = False) -> Prediction:
        with self.torch.inference_mode():
            logits, distances = self.model.head(self.template_features, self._trunk(search_patch))
        return _prediction(logits[0].float().cpu().numpy(), distances[0].float().cpu().numpy())


def _prediction(logits: np.ndarray, distances: np.ndarray) -> Prediction:
    return Prediction(logits, np.zeros((0, *logits.shape[1:]), np.float32), distances)


class NanoTrackOnnxBackend(NanoTrackBackend):
    """The authors' fixed-size ONNX graphs in onnxruntime for the search crop; the template's
    features from the PyTorch trunk (the backbone graph takes 255 x 255 crops only)."""

    name = "onnxruntime"

    def __init__(self, model, folder: Path, threads: Optional[int] = None):
        super().__init__(model, "cpu")
        try:
            import onnxruntime as ort
        except ImportError:
            raise InputError("nano3 --nano3-backend onnxruntime needs the onnxruntime package") from None
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or self.torch.get_num_threads()
        options.log_severity_level = 3  # keep onnxruntime's warnings off the terminal
        sessions = []
        for file in (BACKBONE_ONNX, HEAD_ONNX):
            path = folder / file
            if not path.is_file():
                raise InputError(f"nano3: no ONNX file {path} (the onnxruntime backend needs {BACKBONE_ONNX} "
                                 f"and {HEAD_ONNX} beside the weights)")
            try:
                sessions.append(ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"]))
            except Exception as error:
                raise InputError(f"nano3: onnxruntime cannot load {path} ({type(error).__name__})") from None
        self.backbone, self.head = sessions
        self.template_array = None

    def set_template(self, features: Sequence[np.ndarray]) -> None:
        self.template_array = np.ascontiguousarray(features[0], dtype=np.float32)

    def predict(self, search_patch: np.ndarray, with_features: bool = False) -> Prediction:
        (search,) = self.backbone.run(None, {self.backbone.get_inputs()[0].name: patch_to_tensor_layout(search_patch)})
        names = [i.name for i in self.head.get_inputs()]
        logits, distances = self.head.run(None, {names[0]: self.template_array, names[1]: search})
        return _prediction(logits[0], distances[0])


def _read_weights(path: Path, given) -> dict:
    """NanoTrack v3's state dict from ``path``, read by :func:`hift.io.checkpoint.read_checkpoint`,
    so a file that is no PyTorch checkpoint is one CheckpointError line naming it (and where it
    came from): PyTorch's own message runs to paragraphs of advice."""
    import re

    from hift.errors import CheckpointError
    from hift.io.checkpoint import read_checkpoint
    from hift.models.backbones.mobilenetv3 import nanotrack_v3_state

    option = "--nano3-dir" if given is not None else f"${NANO3_ENV}"
    try:
        data = read_checkpoint(path)
    except CheckpointError as error:
        # the reader's advice for an ONNX file is about hift's --weights, not this option
        reason = re.sub(r" \(hift's exports are folders[^)]*\)", "", str(error))
        raise CheckpointError(f"nano3: {reason} ({option} needs NanoTrack v3's {NANO3_WEIGHTS})") from None
    return nanotrack_v3_state(data, path)


class NanoTrackV3Tracker:
    """NanoTrack v3 with its authors' tracker; ``init(frame, box)``, ``update(frame) -> (box, score)``.

    Frames are BGR uint8 (H, W, 3) (others are converted); boxes (x, y, w, h), 0-based.
    ``network`` is its :class:`~hift.tracking.backend.TrackerBackend`.
    """

    name = "nano3"

    def __init__(self, weights: Union[None, str, Path] = None, backend: str = "torch", device: str = "cpu",
                 threads: Optional[int] = None):
        from hift.models.backbones.mobilenetv3 import default_weights_path
        from hift.models.nanotrack import nanotrack_v3_from_state

        if backend not in BACKENDS:
            raise InputError(f"nano3: unknown backend {backend!r} (use {' or '.join(BACKENDS)})")
        path = model_file(weights, default_weights_path(), NANO3_WEIGHTS, "nano3", "--nano3-dir", NANO3_ENV,
                          "NanoTrack v3 weights")
        model = nanotrack_v3_from_state(_read_weights(path, weights), str(path))
        self.network = (NanoTrackBackend(model, device) if backend == "torch"
                        else NanoTrackOnnxBackend(model, path.parent, threads))
        self.window = cosine_window(OUTPUT_SIZE)
        self.center = None
        self.size = None

    def init(self, frame: np.ndarray, box: Sequence[float]) -> None:
        frame = as_bgr(frame)
        x, y, w, h = (float(v) for v in box)
        if not (w > 0 and h > 0):
            raise InputError(f"nano3: cannot start on a box of size {w}x{h}")
        self.center = np.array([x + (w - 1) / 2, y + (h - 1) / 2])
        self.size = np.array([w, h])
        self.channel_average = np.mean(frame, axis=(0, 1))
        side = round(context_size(w, h, CONTEXT_AMOUNT))
        patch = crop_patch(frame, self.center, EXEMPLAR_SIZE, side, self.channel_average)
        self.network.set_template(self.network.template(patch))

    def update(self, frame: np.ndarray) -> Tuple[Box, float]:
        if self.center is None:
            raise InputError("nano3: update() before init()")
        frame = as_bgr(frame)
        side = context_size(self.size[0], self.size[1], CONTEXT_AMOUNT)
        scale = EXEMPLAR_SIZE / side
        search = crop_patch(frame, self.center, INSTANCE_SIZE, round(side * INSTANCE_SIZE / EXEMPLAR_SIZE),
                            self.channel_average)
        prediction = self.network.predict(search)
        score = softmax_foreground(prediction.cls1)
        boxes = decode_boxes(prediction.loc)
        best, penalty = best_cell(score, boxes, self.size * scale, self.window, WINDOW_INFLUENCE, PENALTY_K)
        rate = penalty[best] * score[best] * LR
        self.center, self.size = smoothed_step(self.center, self.size, boxes[:, best] / scale, rate,
                                               frame.shape[:2], MIN_SIZE)
        width, height = self.size
        return ((float(self.center[0] - width / 2), float(self.center[1] - height / 2), float(width),
                 float(height)), float(score[best]))
