"""Locator policies: where the target is on a search crop, given the network's choice.

The published tracker keeps the network's choice, the best cell of the windowed, penalised score
(:class:`NetworkLocator`, the null policy). :class:`OnlineFilterLocator` (``TrackerParams.online_filter``) locates the target with the online
correlation filter of :mod:`hift.tracking.online` on the search crop's backbone features; the
network's box at the grid cell nearest to the filter's peak gives the size, and that cell's
score and penalty the size-smoothing rate. Where the filter finds no peak worth the name, the
network's choice stands and the filter learns nothing from the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from hift.models.grid import OFFSET as GRID_OFFSET, STRIDE as GRID_STRIDE
from hift.tracking.online import CorrelationFilter, peak_position, stack_levels
from hift.tracking.params import TrackerParams

# The filter works on the backbone's maps: cell u at crop pixel stride x u + origin, the origin
# being the backbone's ``search_feature_origin`` where it has one, else that of a map centred on
# the crop (exact for AlexNet's unpadded convolutions). Stride 8 unless the backend says otherwise.
FEATURE_STRIDE = 8
# Below this response (relative to the first frame's peak) the filter has found nothing (a blank
# frame; on real footage frames on the target peak at 0.4-0.9).
MIN_ONLINE_PEAK = 0.1


@dataclass
class Choice:
    """Where the target is on this frame's search crop."""

    cell: int  # the grid cell whose score and penalty set the size-smoothing rate
    box: np.ndarray  # (dx, dy, w, h) frame pixels: centre offset from the crop's centre, size
    confidence: float  # what update() returns as the score


# what a locator's start() calls for the first frame: (backbone levels of its search crop, scale)
FirstSearch = Callable[[], Tuple[List[np.ndarray], float]]


class NetworkLocator:
    """The published policy: the network's choice stands; needs no backbone features."""

    needs_features = False

    def start(self, first_search: FirstSearch, center: np.ndarray, size: np.ndarray) -> None:
        pass

    def locate(self, levels: Optional[Sequence], boxes: np.ndarray, scale: float, network: Choice) -> Choice:
        return network

    def learn(self, crop_center: np.ndarray, center: np.ndarray, size: np.ndarray, scale: float) -> None:
        pass


class OnlineFilterLocator:
    """Locates with a correlation filter fitted on the first frame and updated on each frame it
    located the target in."""

    needs_features = True

    def __init__(self, params: TrackerParams, feature_origin: Optional[float], feature_stride: int = FEATURE_STRIDE):
        self.params = params
        self.feature_origin = feature_origin
        self.stride = feature_stride
        self.filter = CorrelationFilter(params.online_lambda, params.online_lr, params.online_mask)
        self._located_features = None  # this frame's features, when the filter located the target

    def start(self, first_search: FirstSearch, center: np.ndarray, size: np.ndarray) -> None:
        """Fit the filter on the backbone levels of the first frame's search crop (centred on the target)."""
        levels, scale = first_search()
        self._learn(stack_levels(levels), center, center, size, scale)

    def locate(self, levels: Sequence, boxes: np.ndarray, scale: float, network: Choice) -> Choice:
        """The filter's choice on this crop's levels (``boxes``: the network's (4, cells) boxes in
        crop pixels), or the network's with confidence 0 where the filter finds no peak."""
        features = stack_levels(levels)
        response = self.filter.response(features)
        if not (np.isfinite(response).all() and response.max() >= MIN_ONLINE_PEAK):
            self._located_features = None
            return Choice(network.cell, network.box, 0.0)
        self._located_features = features
        row, col = peak_position(response)
        # (x, y) of the peak from the crop's centre, in crop pixels
        offset = (np.array([col, row]) - self.crop_centre_cell(response.shape)) * self.stride
        grid = int(math.isqrt(boxes.shape[1]))
        peak = offset + (self.params.instance_size - 1) / 2
        j, i = (int(np.clip(round((v - GRID_OFFSET) / GRID_STRIDE), 0, grid - 1)) for v in peak)
        cell = i * grid + j
        box = boxes[:, cell] / scale
        box[:2] = offset / scale
        return Choice(cell, box, float(response.max()))

    def learn(self, crop_center: np.ndarray, center: np.ndarray, size: np.ndarray, scale: float) -> None:
        """Update the filter on the frame just located (crop taken around ``crop_center``, the
        target now at ``center`` with ``size``); nothing when the filter did not locate it."""
        if self._located_features is not None:
            self._learn(self._located_features, crop_center, center, size, scale)
            self._located_features = None

    def _learn(self, features, crop_center, center, size, scale) -> None:
        x, y = (center - crop_center) * scale / self.stride + self.crop_centre_cell(features.shape[-2:])
        width, height = size * scale / self.stride
        sigma = max(self.params.online_sigma * math.sqrt(width * height), 0.5)
        train = self.filter.update if self.filter.numerator is not None else self.filter.fit
        train(features, (y, x), (height, width), sigma)

    def crop_centre_cell(self, shape) -> np.ndarray:
        """(x, y) feature coordinates of the search crop's centre on maps of ``shape`` (h, w)."""
        if self.feature_origin is None:
            return (np.array([shape[1], shape[0]], dtype=np.float64) - 1) / 2
        return np.full(2, ((self.params.instance_size - 1) / 2 - self.feature_origin) / self.stride)


def locator_for(params: TrackerParams, feature_origin: Optional[float], feature_stride: int = FEATURE_STRIDE):
    """The policy ``params`` ask for: the online filter when ``online_filter``, else the network's choice."""
    if params.online_filter:
        return OnlineFilterLocator(params, feature_origin, feature_stride)
    return NetworkLocator()
