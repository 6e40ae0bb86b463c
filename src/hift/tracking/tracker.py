"""The HiFT tracker: crop, score, penalties, cosine window, smoothed size update.

Arithmetic is the published tracker's (``pysot/tracker/hift_tracker.py`` of the ICCV 2021
release), as pinned down by ``shared/reference``; see ``TrackerParams`` for the parameters.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch

from hift.models.grid import OFFSET as GRID_OFFSET, STRIDE as GRID_STRIDE, decode_loc_to_center_boxes
from hift.tracking.crop import context_size, crop_patch, patch_to_tensor_layout
from hift.tracking.online import CorrelationFilter, peak_position, stack_levels
from hift.tracking.params import TrackerParams
from hift.tracking.scoring import combined_score, cosine_window, scale_ratio_penalty, windowed_score

# The online filter works on the backbone's stride-8 maps: cell u at crop pixel 8 u + origin, the
# origin being the backbone's ``search_feature_origin`` where it has one, else that of a map
# centred on the crop (exact for AlexNet's unpadded convolutions).
FEATURE_STRIDE = 8
# Below this response (relative to the first frame's peak) the online filter has found nothing.
MIN_ONLINE_PEAK = 0.1


class ScoreMap(NamedTuple):
    """What one ``update`` saw: HiFT's classification score per grid cell (rows, cols), the frame
    region the cells cover (x, y, w, h in pixels; it may reach past the frame), and the score returned."""

    scores: np.ndarray
    region: Tuple[float, float, float, float]
    score: float


def tracker_params_from_checkpoint(data: Mapping[str, Any], where: str = "<checkpoint>") -> TrackerParams:
    """The tracker parameters a checkpoint carries (``"tracker_params"``, written by hift for a
    model whose parameters were tuned), else the published defaults."""
    stored = data.get("tracker_params") if isinstance(data, Mapping) else None
    if not stored:
        return TrackerParams()
    return TrackerParams().with_overrides(dict(stored), where)


def load_for_tracking(path, device: str = "auto", overrides: Optional[Mapping[str, Any]] = None,
                      where: str = "tracker parameters") -> Tuple[torch.nn.Module, TrackerParams, torch.device]:
    """(model in eval mode, tracker parameters, device) of a checkpoint file read once: the
    parameters it stores (else the published ones) with ``overrides`` applied, checked before the
    network is built; ``where`` names the overrides in errors."""
    from hift.io.checkpoint import model_from_checkpoint, read_checkpoint

    torch_device = resolve_device(device)
    data = read_checkpoint(path)
    params = tracker_params_from_checkpoint(data, str(path)).with_overrides(overrides or {}, where)
    return model_from_checkpoint(data, path, torch_device), params, torch_device


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` -> CUDA when present, else CPU; ``cpu``; ``cuda`` (an error when absent)."""
    from hift.errors import InputError

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("device 'cuda' requested but no CUDA device is available (use --device cpu)")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise InputError(f"unknown device {device!r} (use auto, cpu or cuda)")
    return torch.device(device)


class TorchBackend:
    """Runs the network in PyTorch; the template features are computed once per ``init``."""

    def __init__(self, model: torch.nn.Module, device: str = "auto"):
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.feature_origin = model.search_feature_origin  # crop pixel of search feature cell 0
        self.template_features = None

    @torch.inference_mode()
    def set_template(self, template_patch: np.ndarray) -> None:
        self.template_features = self.first_template_features = self.model.extract(self._tensor(template_patch))

    @torch.inference_mode()
    def blend_template(self, template_patch: np.ndarray, weight: float) -> None:
        """Template features = (1 - weight) x the first template's + weight x ``template_patch``'s."""
        latest = self.model.extract(self._tensor(template_patch))
        self.template_features = [(1 - weight) * first + weight * new
                                  for first, new in zip(self.first_template_features, latest)]

    @torch.inference_mode()
    def features(self, patch: np.ndarray):
        """Backbone features (high, middle, low) of a crop."""
        return self.model.extract(self._tensor(patch))

    @torch.inference_mode()
    def predict(self, search_patch: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cls1 (2,H,W), cls2 (1,H,W), loc (4,H,W)) as float32 numpy arrays; the search crop's
        backbone features stay in ``search_features``."""
        self.search_features = self.features(search_patch)
        outputs = self.model.head_forward(self.search_features, self.template_features)
        return tuple(outputs[k][0].float().cpu().numpy() for k in ("cls1", "cls2", "loc"))

    def _tensor(self, patch: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(patch_to_tensor_layout(patch)).to(self.device)


class HiFTTracker:
    """Two-method tracker: ``init(frame, box)`` then ``update(frame) -> (box, score)``.

    Frames are BGR uint8 (H, W, 3) (grayscale is converted); boxes are (x, y, w, h), 0-based.
    ``backend`` is anything with ``set_template(patch)`` and ``predict(patch)``; by default the
    network runs in PyTorch on ``device``. The template update also needs
    ``blend_template(patch, weight)``; the online filter ``features(patch)``, the
    ``search_features`` of the last ``predict`` and ``feature_origin`` (None: maps centred on the crop).
    """

    name = "hift"

    def __init__(self, model: Optional[torch.nn.Module] = None, params: Optional[TrackerParams] = None,
                 device: str = "auto", backend=None):
        if backend is None:
            if model is None:
                raise ValueError("HiFTTracker needs a model or a backend")
            backend = TorchBackend(model, device)
        self.backend = backend
        self.params = params or TrackerParams()
        self.window = None
        self.center = None
        self.size = None

    @classmethod
    def from_checkpoint(cls, path=None, device: str = "auto", **param_overrides) -> "HiFTTracker":
        """The tracker of a checkpoint file (default: the model shipped with hift) with the tracker
        parameters stored in it, then ``param_overrides`` (e.g. ``window_influence=0.5``)."""
        from hift.errors import InputError
        from hift.io.checkpoint import default_weights_path

        path = path or default_weights_path()
        if path is None:
            raise InputError("no checkpoint given and this installation ships no default model")
        model, params, torch_device = load_for_tracking(path, device, param_overrides)
        return cls(model, params, device=str(torch_device))

    @staticmethod
    def _as_bgr(frame: np.ndarray) -> np.ndarray:
        if frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] != 3) or frame.dtype != np.uint8:
            from hift.io.frames import to_bgr_uint8

            return to_bgr_uint8(frame)
        return frame

    def init(self, frame: np.ndarray, box: Sequence[float]) -> None:
        frame = self._as_bgr(frame)
        x, y, w, h = (float(v) for v in box)
        p = self.params
        self.center = np.array([x + (w - 1) / 2, y + (h - 1) / 2])
        self.size = np.array([w, h])
        # The first frame's rounded template side is reused for the search crop of large targets.
        self.template_side = round(context_size(w, h, p.context_amount))
        self.channel_mean = np.mean(frame, axis=(0, 1))
        template = crop_patch(frame, self.center, p.exemplar_size, self.template_side, self.channel_mean)
        self._require(p.template_update > 0, "template_update", "blend_template", "can blend templates")
        self._require(p.online_filter, "online_filter", "features", "gives its backbone features")
        self.backend.set_template(template)
        self.window = None
        self.frames_tracked = 0
        self.online = None
        self._score_map: Optional[ScoreMap] = None
        if p.online_filter:
            self.online = CorrelationFilter(p.online_lambda, p.online_lr, p.online_mask)
            search, scale = self._search_crop(frame)
            self._train_online(stack_levels(self.backend.features(search)), self.center, scale)

    def _require(self, wanted, parameter: str, method: str, ability: str) -> None:
        if wanted and not callable(getattr(self.backend, method, None)):
            from hift.errors import InputError

            name = getattr(self.backend, "name", type(self.backend).__name__)
            raise InputError(f"{parameter} needs a backend that {ability}; the {name} backend cannot")

    def _search_crop(self, frame: np.ndarray):
        """(search crop around the current center, crop pixels per frame pixel)."""
        p = self.params
        frame_height, frame_width = frame.shape[:2]
        side = context_size(self.size[0], self.size[1], p.context_amount)
        if self.size[0] * self.size[1] > 0.5 * frame_height * frame_width:
            side = self.template_side
        scale = p.exemplar_size / side
        search_side = round(side * (p.instance_size / p.exemplar_size))
        return crop_patch(frame, self.center, p.instance_size, search_side, self.channel_mean), scale

    def _train_online(self, features: np.ndarray, crop_center: np.ndarray, scale: float) -> None:
        """Fit (first frame) or update the online filter on the features of the search crop taken
        around ``crop_center``, the target now being at ``self.center`` with ``self.size``."""
        p = self.params
        x, y = (self.center - crop_center) * scale / FEATURE_STRIDE + self._crop_centre_cell(features.shape[-2:])
        width, height = self.size * scale / FEATURE_STRIDE
        sigma = max(p.online_sigma * math.sqrt(width * height), 0.5)
        train = self.online.update if self.online.numerator is not None else self.online.fit
        train(features, (y, x), (height, width), sigma)

    def _crop_centre_cell(self, shape) -> np.ndarray:
        """(x, y) feature coordinates of the search crop's centre on maps of ``shape`` (h, w)."""
        origin = getattr(self.backend, "feature_origin", None)
        if origin is None:
            return (np.array([shape[1], shape[0]], dtype=np.float64) - 1) / 2
        return np.full(2, ((self.params.instance_size - 1) / 2 - origin) / FEATURE_STRIDE)

    def _locate(self, response: np.ndarray, boxes: np.ndarray, scale: float) -> Tuple[int, np.ndarray]:
        """(grid cell nearest to the filter's peak, box: centre offset at the peak in frame pixels,
        size of the network's box at that cell)."""
        row, col = peak_position(response)
        # (x, y) of the peak from the crop's centre, in crop pixels
        offset = (np.array([col, row]) - self._crop_centre_cell(response.shape)) * FEATURE_STRIDE
        grid = int(math.isqrt(boxes.shape[1]))
        peak = offset + (self.params.instance_size - 1) / 2
        j, i = (int(np.clip(round((v - GRID_OFFSET) / GRID_STRIDE), 0, grid - 1)) for v in peak)
        best = i * grid + j
        box = boxes[:, best] / scale
        box[:2] = offset / scale
        return best, box

    def last_score_map(self) -> Optional[ScoreMap]:
        """The classification score map of the last ``update`` and where it lies in the frame
        (None before the first update), whatever the backend: for drawing confidence maps."""
        return getattr(self, "_score_map", None)

    def update(self, frame: np.ndarray) -> Tuple[Tuple[float, float, float, float], float]:
        if self.center is None:
            raise RuntimeError("call init() before update()")
        frame = self._as_bgr(frame)
        p = self.params
        frame_height, frame_width = frame.shape[:2]
        search, scale = self._search_crop(frame)

        cls1, cls2, loc = self.backend.predict(search)
        boxes = decode_loc_to_center_boxes(loc)  # (4, cells): cx, cy offsets, w, h in crop pixels
        score = combined_score(cls1, cls2, p.cls1_weight, p.cls2_weight)
        if self.window is None or self.window.size != score.size:
            self.window = cosine_window(int(math.isqrt(score.size)))
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            penalty = scale_ratio_penalty(boxes[2], boxes[3], self.size[0] * scale, self.size[1] * scale,
                                          p.penalty_k)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            ranked = windowed_score(score, penalty, self.window, p.window_influence)
        # A cell whose predicted box has negative extent gets a NaN penalty (sqrt of a negative);
        # the published argmax would pick it. Rank such cells last; finite cases are unchanged.
        best = int(np.argmax(np.where(np.isnan(ranked), -np.inf, ranked)))

        box = boxes[:, best] / scale
        confidence = score[best]
        located = False
        if self.online is not None:
            search_features = stack_levels(self.backend.search_features)
            response = self.online.response(search_features)
            # no peak worth the name (a blank frame; on real footage frames on the target peak at
            # 0.4-0.9): keep the network's choice and learn nothing from this frame
            located = bool(np.isfinite(response).all() and response.max() >= MIN_ONLINE_PEAK)
            confidence = float(response.max()) if located else 0.0
            if located:
                best, box = self._locate(response, boxes, scale)
        lr = penalty[best] * score[best] * p.lr
        crop_center = self.center
        cx = box[0] + self.center[0]
        cy = box[1] + self.center[1]
        width = self.size[0] * (1 - lr) + box[2] * lr
        height = self.size[1] * (1 - lr) + box[3] * lr
        cx = max(0.0, min(cx, frame_width))
        cy = max(0.0, min(cy, frame_height))
        width = max(p.min_size, min(width, frame_width))
        height = max(p.min_size, min(height, frame_height))
        grid = int(math.isqrt(score.size))
        side = grid * GRID_STRIDE / scale  # the cells, GRID_STRIDE crop pixels each, about the crop centre
        left = (GRID_OFFSET - GRID_STRIDE / 2 - (p.instance_size - 1) / 2) / scale
        self._score_map = ScoreMap(score.reshape(grid, grid), (float(crop_center[0] + left),
                                   float(crop_center[1] + left), float(side), float(side)), float(confidence))
        self.center = np.array([cx, cy])
        self.size = np.array([width, height])
        self.frames_tracked += 1
        if located:
            self._train_online(search_features, crop_center, scale)
        if p.template_update > 0 and self.frames_tracked % p.template_update_every == 0:
            side = round(context_size(width, height, p.context_amount))
            self.backend.blend_template(crop_patch(frame, self.center, p.exemplar_size, side, self.channel_mean),
                                        p.template_update)
        return (float(cx - width / 2), float(cy - height / 2), float(width), float(height)), float(confidence)
