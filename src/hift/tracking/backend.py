"""The backend contract: what a tracker needs of the network that runs for it.

A backend runs a Siamese network's two branches on crops the tracker cuts, numpy in, numpy out
(float32 arrays, never torch tensors):

- ``template(patch)``: the template branch's features of a uint8 (H, W, 3) BGR crop, returned
  (the backend's state does not change);
- ``set_template(features)``: use these template features from now on. The template policy
  (:mod:`hift.tracking.template`) blends ``(1 - w) x first + w x new`` once, in numpy, for every
  backend, and hands the result back here;
- ``predict(search_patch, with_features=False)``: a :class:`Prediction` of a search crop; its
  ``features`` are the crop's backbone levels (each (1, C, H, W)) when ``with_features`` and the
  backend ``offers_search_features``, else None;
- ``features(search_patch)``: the backbone levels of any search-sized crop.

``feature_origin`` and ``feature_stride`` place the levels on the crop (cell u at crop pixel
stride x u + origin; origin None: maps centred on the crop), as the online filter needs. They are
set in the constructor, never patched afterwards. ``timer`` receives the stages ``backbone`` and
``head`` where the backend can tell them apart.

Implementations: :class:`hift.tracking.eager.EagerBackend`; in :mod:`hift.deploy.backends` the
fused, onnxruntime and int8 backends; NanoTrack v3's in :mod:`hift.tracking.nanotrack_v3`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import List, NamedTuple, Optional, Sequence

import numpy as np

from hift.tracking.timing import NO_TIMING


class Prediction(NamedTuple):
    """A network's outputs on one search crop: classification cls1 (2, h, w) and cls2 (1, h, w)
    (a network with one classification branch gives cls2 of shape (0, h, w)), box regression
    loc (4, h, w), and the crop's backbone levels when asked for and offered (else None)."""

    cls1: np.ndarray
    cls2: np.ndarray
    loc: np.ndarray
    features: Optional[List[np.ndarray]] = None


class TrackerBackend(ABC):
    """Base class of the backends; the tracker reads the ``offers_*`` flags, never probes."""

    name: str = "backend"
    offers_search_features: bool = False
    # False only for a backend whose template() cannot run again after the first (none of hift's)
    offers_template_update: bool = True
    # crop pixel of search feature cell 0 (cell u at stride x u + origin); None: centred maps
    feature_origin: Optional[float] = None
    feature_stride: int = 8  # crop pixels per cell of the backbone levels
    timer = NO_TIMING  # stages "backbone" and "head" where the backend can tell them apart

    @abstractmethod
    def template(self, patch: np.ndarray) -> List[np.ndarray]:
        """The template branch's features of a uint8 BGR template crop (state unchanged)."""

    @abstractmethod
    def set_template(self, features: Sequence[np.ndarray]) -> None:
        """Use ``features`` (as :meth:`template` returns them) as the template from now on."""

    @abstractmethod
    def predict(self, search_patch: np.ndarray, with_features: bool = False) -> Prediction:
        """The outputs on a search crop (the template must be set); its backbone levels too when
        ``with_features`` and :attr:`offers_search_features`."""

    def features(self, search_patch: np.ndarray) -> List[np.ndarray]:
        """Backbone levels (high, middle, low) of a search-sized crop."""
        if not self.offers_search_features:
            raise NotImplementedError(f"the {self.name} backend gives no backbone features")
        return list(self.predict(search_patch, with_features=True).features)


def as_numpy_levels(levels) -> List[np.ndarray]:
    """Feature levels (torch tensors on any device, or arrays) as float32 numpy arrays."""
    out = []
    for level in levels:
        if hasattr(level, "detach"):
            level = level.detach().float().cpu().numpy()
        out.append(np.asarray(level, dtype=np.float32))
    return out
