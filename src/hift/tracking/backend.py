"""What :class:`hift.tracking.tracker.HiFTTracker` needs of the network that runs for it.

A backend runs HiFT's two branches on crops the tracker cuts: the template branch once per
target (``set_template``), the search branch and the head once per frame (``predict``). Crops
are uint8 (H, W, 3) BGR; outputs are float32 numpy arrays cls1 (2, h, w), cls2 (1, h, w) and
loc (4, h, w). Two extras, which a backend says whether it offers:

- ``offers_template_update``: ``blend_template(patch, weight)`` sets the template to
  (1 - weight) x the first template's features + weight x ``patch``'s (the template update);
- ``offers_search_features``: ``predict_with_features`` also returns the search crop's backbone
  levels, and ``features(patch)`` gives them for any search-sized crop (the online filter),
  ``feature_origin`` placing them on the crop (None: the maps are centred on it).

Implementations: ``hift.deploy.backends`` (eager, fused, onnxruntime, int8).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import List, Optional, Sequence, Tuple

import numpy as np

from hift.tracking.timing import NO_TIMING

Outputs = Tuple[np.ndarray, np.ndarray, np.ndarray]  # cls1, cls2, loc of one crop


class TrackerBackend(ABC):
    """Base class of the backends; the tracker reads the ``offers_*`` flags, never probes."""

    name: str = "backend"
    offers_template_update: bool = False
    offers_search_features: bool = False
    # crop pixel of search feature cell 0 (cell u at stride x u + origin); None: centred maps
    feature_origin: Optional[float] = None
    feature_stride: int = 8  # crop pixels per cell of the backbone levels
    timer = NO_TIMING  # stages "backbone" and "head" where the backend can tell them apart

    @abstractmethod
    def set_template(self, template_patch: np.ndarray) -> None:
        """Run the template branch on a template crop and keep its features."""

    @abstractmethod
    def predict_with_features(self, search_patch: np.ndarray) -> Tuple[Outputs, Optional[Sequence]]:
        """(cls1, cls2, loc) of a search crop, and its backbone levels (each (1, C, H, W), numpy
        or torch) when the backend offers them, else None."""

    def predict(self, search_patch: np.ndarray) -> Outputs:
        """(cls1, cls2, loc) of a search crop (the template must be set)."""
        return self.predict_with_features(search_patch)[0]

    def blend_template(self, template_patch: np.ndarray, weight: float) -> None:
        """Template = (1 - weight) x the first template's features + weight x ``template_patch``'s."""
        raise NotImplementedError(f"the {self.name} backend cannot blend templates")

    def features(self, search_patch: np.ndarray) -> List:
        """Backbone levels (high, middle, low) of a search-sized crop."""
        features = self.predict_with_features(search_patch)[1] if self.offers_search_features else None
        if features is None:
            raise NotImplementedError(f"the {self.name} backend gives no backbone features")
        return list(features)
