"""The HiFT tracker: crop, score, penalties, cosine window, smoothed size update.

Arithmetic is the published tracker's (``pysot/tracker/hift_tracker.py`` of the ICCV 2021
release), as pinned down by ``shared/reference``; see ``TrackerParams`` for the parameters.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch

from hift.io.frames import as_bgr
from hift.models.grid import OFFSET as GRID_OFFSET, STRIDE as GRID_STRIDE, decode_loc_to_center_boxes
from hift.tracking.backend import TrackerBackend
from hift.tracking.crop import context_size, crop_patch
from hift.tracking.device import resolve_device
from hift.tracking.locator import Choice, NetworkLocator, locator_for
from hift.tracking.params import TrackerParams
from hift.tracking.scale import NetworkSize, size_policy_for
from hift.tracking.scoring import best_cell, combined_score, cosine_window, smoothed_step
from hift.tracking.template import FixedTemplate, template_policy_for
from hift.tracking.timing import NO_TIMING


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


class HiFTTracker:
    """Two-method tracker: ``init(frame, box)`` then ``update(frame) -> (box, score)``.

    Frames are BGR uint8 (H, W, 3) (grayscale is converted); boxes are (x, y, w, h), 0-based.
    ``backend`` is a :class:`~hift.tracking.backend.TrackerBackend`; by default the model runs
    in eager PyTorch on ``device``. The template update needs one that offers template updates,
    the online filter one that offers its search features.
    """

    name = "hift"

    def __init__(self, model: Optional[torch.nn.Module] = None, params: Optional[TrackerParams] = None,
                 device: str = "auto", backend: Optional[TrackerBackend] = None):
        if backend is None:
            if model is None:
                raise ValueError("HiFTTracker needs a model or a backend")
            from hift.tracking.eager import EagerBackend

            backend = EagerBackend(model, resolve_device(device))
        self.backend = backend
        self.params = params or TrackerParams()
        self.timer = NO_TIMING  # hift bench sets a StageTimer
        self.locator = NetworkLocator()
        self.template_policy = FixedTemplate()
        self.size_policy = NetworkSize()
        self._score_map: Optional[ScoreMap] = None
        self.window = None
        self.center = None
        self.size = None

    @classmethod
    def from_checkpoint(cls, path=None, device: str = "auto", backend: str = "auto",
                        **param_overrides) -> "HiFTTracker":
        """The tracker of a checkpoint file (default: the model shipped with hift) with the tracker
        parameters stored in it, then ``param_overrides`` (e.g. ``window_influence=0.5``), run by
        ``backend`` (default auto, as the CLI): :func:`hift.build_tracker` builds it."""
        import hift  # the factory sits above this layer: reached through the package's entry point

        from hift.errors import InputError
        from hift.io.checkpoint import default_weights_path

        if path is None and default_weights_path() is None:
            raise InputError("no checkpoint given and this installation ships no default model")
        return hift.build_tracker(path, backend=backend, device=device, params=dict(param_overrides))

    def init(self, frame: np.ndarray, box: Sequence[float]) -> None:
        frame = as_bgr(frame)
        x, y, w, h = (float(v) for v in box)
        p = self.params
        self._require(p.template_update > 0, "template_update", self.backend.offers_template_update,
                      "can blend templates")
        self._require(p.online_filter, "online_filter", self.backend.offers_search_features,
                      "gives its backbone features")
        self.center = np.array([x + (w - 1) / 2, y + (h - 1) / 2])
        self.size = np.array([w, h])
        # The first frame's rounded template side is reused for the search crop of large targets.
        self.template_side = round(context_size(w, h, p.context_amount))
        self.channel_mean = np.mean(frame, axis=(0, 1))
        features = self.backend.template(crop_patch(frame, self.center, p.exemplar_size, self.template_side,
                                                    self.channel_mean))
        self.backend.set_template(features)
        self.window = None
        self._score_map = None
        self.template_policy = template_policy_for(p)
        self.template_policy.start(features)
        self.locator = locator_for(p, self.backend.feature_origin, self.backend.feature_stride)
        self.locator.start(lambda: self._first_search_levels(frame), self.center, self.size)
        self.size_policy = size_policy_for(p)
        self.size_policy.start(frame, self.center, self.size)

    def _first_search_levels(self, frame: np.ndarray):
        """(backbone levels of the search crop around the target, crop pixels per frame pixel)."""
        search, scale = self._search_crop(frame)
        return self.backend.features(search), scale

    def _require(self, wanted, parameter: str, offered: bool, ability: str) -> None:
        if wanted and not offered:
            from hift.errors import InputError

            raise InputError(f"{parameter} needs a backend that {ability}; the {self.backend.name} backend cannot")

    def _search_crop(self, frame: np.ndarray):
        """(search crop around the current center, crop pixels per frame pixel)."""
        p = self.params
        frame_height, frame_width = frame.shape[:2]
        side = context_size(self.size[0], self.size[1], p.context_amount)
        if self.size[0] * self.size[1] > 0.5 * frame_height * frame_width:
            side = self.template_side
        scale = p.exemplar_size / side
        search_side = round(side * (p.instance_size / p.exemplar_size))
        with self.timer.stage("crop"):
            return crop_patch(frame, self.center, p.instance_size, search_side, self.channel_mean), scale

    def last_score_map(self) -> Optional[ScoreMap]:
        """The classification score map of the last ``update`` and where it lies in the frame
        (None before the first update), whatever the backend: for drawing confidence maps."""
        return self._score_map

    def update(self, frame: np.ndarray) -> Tuple[Tuple[float, float, float, float], float]:
        """The published step (the network's best cell, a smoothed size), with the locator and the
        template policy the parameters ask for."""
        if self.center is None:
            raise RuntimeError("call init() before update()")
        frame = as_bgr(frame)
        search, scale = self._search_crop(frame)
        with self.timer.stage("network"):
            prediction = self.backend.predict(search, with_features=self.locator.needs_features)
        with self.timer.stage("post"):
            boxes = decode_loc_to_center_boxes(prediction.loc)  # (4, cells): cx, cy offsets, w, h in crop pixels
            score, penalty, choice = self._network_choice(prediction.cls1, prediction.cls2, boxes, scale)
        with self.timer.stage("locator"):
            choice = self.locator.locate(prediction.features, boxes, scale, choice)
        with self.timer.stage("post"):
            crop_center = self.center
            rate = penalty[choice.cell] * score[choice.cell] * self.params.lr
            self.center, self.size = smoothed_step(self.center, self.size, choice.box, rate, frame.shape[:2],
                                                   self.params.min_size)
            size = self.size_policy.refine(frame, self.center, self.size)
            self.size = np.clip(size, self.params.min_size, [frame.shape[1], frame.shape[0]])
            self._score_map = self._map_of(score, crop_center, scale, choice.confidence)
        with self.timer.stage("locator"):
            self.locator.learn(crop_center, self.center, self.size, scale)
        with self.timer.stage("template"):
            self.template_policy.after_update(self.backend, frame, self.center, self.size, self.channel_mean)
        width, height = self.size
        return (float(self.center[0] - width / 2), float(self.center[1] - height / 2), float(width),
                float(height)), float(choice.confidence)

    def _network_choice(self, cls1, cls2, boxes, scale):
        """(score, scale/ratio penalty, choice) of the published tracker: the cell of the best
        penalised, windowed score."""
        p = self.params
        score = combined_score(cls1, cls2, p.cls1_weight, p.cls2_weight)
        if self.window is None or self.window.size != score.size:
            self.window = cosine_window(int(math.isqrt(score.size)))
        best, penalty = best_cell(score, boxes, self.size * scale, self.window, p.window_influence, p.penalty_k)
        return score, penalty, Choice(best, boxes[:, best] / scale, float(score[best]))

    def _map_of(self, score: np.ndarray, crop_center: np.ndarray, scale: float, confidence: float) -> ScoreMap:
        grid = int(math.isqrt(score.size))
        side = grid * GRID_STRIDE / scale  # the cells, GRID_STRIDE crop pixels each, about the crop centre
        left = (GRID_OFFSET - GRID_STRIDE / 2 - (self.params.instance_size - 1) / 2) / scale
        return ScoreMap(score.reshape(grid, grid), (float(crop_center[0] + left), float(crop_center[1] + left),
                                                    float(side), float(side)), float(confidence))
