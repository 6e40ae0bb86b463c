"""Template policies: what happens to the template after each frame.

The published tracker keeps the first frame's template (:class:`FixedTemplate`).
:class:`BlendedTemplate` (``TrackerParams.template_update`` > 0, not published) sets it every
``template_update_every`` frames to (1 - u) x the first frame's features + u x those of a
template crop at the current box.
"""

from __future__ import annotations

import numpy as np

from hift.tracking.backend import TrackerBackend
from hift.tracking.crop import context_size, crop_patch
from hift.tracking.params import TrackerParams


class FixedTemplate:
    """The published policy: the first frame's template, unchanged."""

    def start(self) -> None:
        pass

    def after_update(self, backend: TrackerBackend, frame: np.ndarray, center: np.ndarray, size: np.ndarray,
                     channel_mean: np.ndarray) -> None:
        pass


class BlendedTemplate:
    """Blend a template crop at the current box into the template every few frames."""

    def __init__(self, params: TrackerParams):
        self.params = params
        self.frames = 0

    def start(self) -> None:
        self.frames = 0

    def after_update(self, backend: TrackerBackend, frame: np.ndarray, center: np.ndarray, size: np.ndarray,
                     channel_mean: np.ndarray) -> None:
        self.frames += 1
        p = self.params
        if self.frames % p.template_update_every == 0:
            side = round(context_size(size[0], size[1], p.context_amount))
            backend.blend_template(crop_patch(frame, center, p.exemplar_size, side, channel_mean), p.template_update)
