"""Template policies: what happens to the template after each frame.

The published tracker keeps the first frame's template (:class:`FixedTemplate`).
:class:`BlendedTemplate` (``TrackerParams.template_update`` > 0, not published) sets it every
``template_update_every`` frames to (1 - u) x the first frame's features + u x those of a
template crop at the current box: blended here, in numpy, for every backend
(``backend.template`` gives the new features, ``backend.set_template`` takes the blend).
"""

from __future__ import annotations

from typing import List, Sequence

import numpy as np

from hift.tracking.backend import TrackerBackend
from hift.tracking.crop import context_size, crop_patch
from hift.tracking.params import TrackerParams


def blend_features(first: Sequence[np.ndarray], latest: Sequence[np.ndarray], weight: float) -> List[np.ndarray]:
    """``(1 - weight) x first + weight x latest``, level by level, in the first features' dtype."""
    return [((1 - weight) * np.asarray(a) + weight * np.asarray(b)).astype(np.asarray(a).dtype, copy=False)
            for a, b in zip(first, latest)]


class FixedTemplate:
    """The published policy: the first frame's template, unchanged."""

    def start(self, first_features: Sequence[np.ndarray]) -> None:
        pass

    def after_update(self, backend: TrackerBackend, frame: np.ndarray, center: np.ndarray, size: np.ndarray,
                     channel_mean: np.ndarray) -> None:
        pass


class BlendedTemplate:
    """Blend a template crop at the current box into the template every few frames."""

    def __init__(self, params: TrackerParams):
        self.params = params
        self.frames = 0
        self.first_features: List[np.ndarray] = []

    def start(self, first_features: Sequence[np.ndarray]) -> None:
        self.frames = 0
        self.first_features = list(first_features)

    def after_update(self, backend: TrackerBackend, frame: np.ndarray, center: np.ndarray, size: np.ndarray,
                     channel_mean: np.ndarray) -> None:
        self.frames += 1
        p = self.params
        if self.frames % p.template_update_every == 0:
            side = round(context_size(size[0], size[1], p.context_amount))
            latest = backend.template(crop_patch(frame, center, p.exemplar_size, side, channel_mean))
            backend.set_template(blend_features(self.first_features, latest, p.template_update))


def template_policy_for(params: TrackerParams):
    """The policy ``params`` ask for: blended when ``template_update`` > 0, else fixed."""
    return BlendedTemplate(params) if params.template_update > 0 else FixedTemplate()
