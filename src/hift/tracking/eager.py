"""The eager backend: the HiFT network in plain PyTorch (what ``HiFTTracker(model)`` runs).

It lives with the tracker so that the tracking layer can run a model on its own; the faster
backends (fused, onnxruntime, int8) are in :mod:`hift.deploy.backends`.
"""

from __future__ import annotations

from typing import Tuple, Union

import numpy as np
import torch

from hift.tracking.backend import TrackerBackend
from hift.tracking.crop import patch_to_tensor_layout


class EagerBackend(TrackerBackend):
    """The network in plain PyTorch; the template features are computed once per ``set_template``."""

    name = "eager"
    offers_template_update = True
    offers_search_features = True

    def __init__(self, model: torch.nn.Module, device: Union[str, torch.device] = "cpu"):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.feature_origin = model.search_feature_origin
        self.feature_stride = model.feature_stride
        self.template_features = self.first_template_features = None

    def _tensor(self, patch: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(patch_to_tensor_layout(patch)).to(self.device)

    def _template_features(self, patch: np.ndarray):
        return self.model.extract(self._tensor(patch))

    @torch.inference_mode()
    def set_template(self, template_patch: np.ndarray) -> None:
        self.template_features = self.first_template_features = self._template_features(template_patch)

    @torch.inference_mode()
    def blend_template(self, template_patch: np.ndarray, weight: float) -> None:
        latest = self._template_features(template_patch)
        self.template_features = [(1 - weight) * first + weight * new
                                  for first, new in zip(self.first_template_features, latest)]

    @torch.inference_mode()
    def features(self, search_patch: np.ndarray):
        return self.model.extract(self._tensor(search_patch))

    @torch.inference_mode()
    def predict_with_features(self, search_patch: np.ndarray):
        if self.template_features is None:
            raise RuntimeError("set_template() before predict()")
        with self.timer.stage("backbone"):
            features = self.features(search_patch)
        with self.timer.stage("head"):
            return tuple(output[0].float().cpu().numpy() for output in self._head(features)), features

    def _head(self, features) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        outputs = self.model.head_forward(features, self.template_features)
        return outputs["cls1"], outputs["cls2"], outputs["loc"]
