"""The eager backend: the HiFT network in plain PyTorch (what ``HiFTTracker(model)`` runs).

It lives with the tracker so that the tracking layer can run a model on its own; the faster
backends (fused, onnxruntime, int8) are in :mod:`hift.deploy.backends`.
"""

from __future__ import annotations

from typing import List, Sequence, Tuple, Union

import numpy as np
import torch

from hift.tracking.backend import Prediction, TrackerBackend, as_numpy_levels
from hift.tracking.crop import patch_to_tensor_layout


class EagerBackend(TrackerBackend):
    """The network in plain PyTorch. Subclasses change how a crop becomes a tensor (``_tensor``),
    which network runs each branch (``_template_levels``, ``_search_levels``) and the head (``_head``)."""

    name = "eager"
    offers_search_features = True

    def __init__(self, model: torch.nn.Module, device: Union[str, torch.device] = "cpu"):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.feature_origin = model.search_feature_origin
        self.feature_stride = model.feature_stride
        self.template_features = None  # torch tensors on the device, as the head takes them

    def _tensor(self, patch: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(patch_to_tensor_layout(patch)).to(self.device)

    def _template_levels(self, patch: np.ndarray) -> List[torch.Tensor]:
        return self.model.extract(self._tensor(patch))

    def _search_levels(self, patch: np.ndarray) -> List[torch.Tensor]:
        return self.model.extract(self._tensor(patch))

    @torch.inference_mode()
    def template(self, patch: np.ndarray) -> List[np.ndarray]:
        return as_numpy_levels(self._template_levels(patch))

    def set_template(self, features: Sequence[np.ndarray]) -> None:
        self.template_features = [torch.as_tensor(np.asarray(level, dtype=np.float32)).to(self.device)
                                  for level in features]

    @torch.inference_mode()
    def features(self, search_patch: np.ndarray) -> List[np.ndarray]:
        return as_numpy_levels(self._search_levels(search_patch))

    @torch.inference_mode()
    def predict(self, search_patch: np.ndarray, with_features: bool = False) -> Prediction:
        if self.template_features is None:
            raise RuntimeError("set_template() before predict()")
        with self.timer.stage("backbone"):
            levels = self._search_levels(search_patch)
        with self.timer.stage("head"):
            cls1, cls2, loc = (output[0].float().cpu().numpy() for output in self._head(levels))
        return Prediction(cls1, cls2, loc, as_numpy_levels(levels) if with_features else None)

    def _head(self, features) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        outputs = self.model.head_forward(features, self.template_features)
        return outputs["cls1"], outputs["cls2"], outputs["loc"]
