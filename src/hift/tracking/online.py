"""The online correlation filter that locates the target on the network's search features.

Not in the published tracker. The Siamese head scores each cell by how much it looks like the
template, and a network trained on little data learns that as "looks like the category": a second
rider or bird scores as high as the target. A discriminative correlation filter fitted online,
on the first frame and then every frame, answers the instance question instead, the way
MOSSE/DSST do on hand-made features and ATOM/DiMP on deep ones.

Convention (multi-channel DSST, Danelljan et al. 2014, one running numerator and denominator):
for training features ``x`` (C, H, W) and a Gaussian label ``y`` centred on the target,

    A_c = conj(Y) X_c,   B = sum_c conj(X_c) X_c,   r(z) = IFFT(sum_c conj(A_c) Z_c / (B + lambda))

and each later sample updates ``A <- (1 - lr) A + lr A_new``, the same for ``B``. Choices that
differ from textbook DSST, each measured (see MODEL.md):

- The training sample is windowed by a raised cosine about ``mask`` x the target's size, centred
  on the target, not by a window over the whole crop: with the whole crop, the filter learns the
  background around the target and, on a static background, keeps answering "where the target
  was" while the target moves on (the motivation of SRDCF/CSR-DCF's spatial constraints, here
  in its simplest form). Search features are windowed by a cosine over the whole crop.
- Features are scaled to unit mean energy and ``lambda`` is relative (a fraction of the mean of
  ``B``), so nothing depends on the features' scale.
- Responses are divided by the peak response on the first training sample: 1 means "as strong
  as on the first frame".
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
import torch


def circular_gaussian_label(height: int, width: int, center_row: float, center_col: float, sigma: float) -> np.ndarray:
    """exp(-d^2 / (2 sigma^2)) with d the *circular* distance to (row, col), peak 1: the filter
    sees its training window as periodic, so the label wraps too."""
    rows = np.arange(height, dtype=np.float64)[:, None] - center_row
    cols = np.arange(width, dtype=np.float64)[None, :] - center_col
    rows = (rows + height / 2) % height - height / 2
    cols = (cols + width / 2) % width - width / 2
    return np.exp(-(rows ** 2 + cols ** 2) / (2 * sigma ** 2))


def raised_cosine(length: int, center: float, width: float) -> np.ndarray:
    """cos^2(pi d / width) for distances d < width / 2 from ``center`` on 0..length-1, else 0."""
    distance = np.abs(np.arange(length, dtype=np.float64) - center)
    return np.where(distance < width / 2, np.cos(np.pi * distance / max(width, 1e-6)) ** 2, 0.0)


def peak_position(image: np.ndarray) -> Tuple[float, float]:
    """(row, col) of the maximum, refined to a fraction of a cell by a parabola through it and its
    two neighbours on each axis (no refinement at the border or where they are not concave)."""
    row, col = np.unravel_index(int(np.argmax(image)), image.shape)

    def offset(before, at, after):
        curvature = before - 2 * at + after
        return float(np.clip(0.5 * (before - after) / curvature, -0.5, 0.5)) if curvature < 0 else 0.0

    height, width = image.shape
    drow = offset(image[row - 1, col], image[row, col], image[row + 1, col]) if 0 < row < height - 1 else 0.0
    dcol = offset(image[row, col - 1], image[row, col], image[row, col + 1]) if 0 < col < width - 1 else 0.0
    return row + drow, col + dcol


def stack_levels(levels: Sequence) -> torch.Tensor:
    """Feature levels of one crop (each (1, C, H, W), torch tensors or numpy arrays) -> one float32
    (sum of C, h, w) tensor on the levels' device. Levels of different sizes (AlexNet's 30, 28, 26
    on a search crop: unpadded convolutions) are cropped about their centres to the smallest,
    where they are aligned."""
    levels = [torch.as_tensor(level)[0].float() for level in levels]
    height = min(level.shape[-2] for level in levels)
    width = min(level.shape[-1] for level in levels)

    def central(level):
        top, left = (level.shape[-2] - height) // 2, (level.shape[-1] - width) // 2
        return level[:, top:top + height, left:left + width]

    return torch.cat([central(level) for level in levels], dim=0)


class CorrelationFilter:
    """Multi-channel DCF on (C, H, W) feature maps (torch tensors or numpy arrays; the filter's
    state lives on their device); the module docstring gives the convention.

    ``regularisation`` is the relative ``lambda``, ``learning_rate`` the running-average rate of
    :meth:`update`, ``mask`` the width of the training window in target sizes. Positions and
    sizes are in feature cells: (row, col) of the target's centre, (height, width) of the target,
    ``sigma`` of the label.
    """

    def __init__(self, regularisation: float = 0.01, learning_rate: float = 0.02, mask: float = 1.5):
        self.regularisation = regularisation
        self.learning_rate = learning_rate
        self.mask = mask
        self.numerator = None
        self.denominator = None
        self.reference = 1.0
        self._search_window = None

    @staticmethod
    def _spectrum(features: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        windowed = features * window
        # unit mean energy, so that lambda and the response do not depend on the features' scale
        windowed = windowed / (windowed.square().mean().sqrt() + 1e-12)
        return torch.fft.rfft2(windowed)

    def _sample(self, features, center, size, sigma):
        features = torch.as_tensor(features, dtype=torch.float32)
        height, width = features.shape[-2:]
        window = np.outer(raised_cosine(height, center[0], self.mask * size[0]),
                          raised_cosine(width, center[1], self.mask * size[1]))
        spectrum = self._spectrum(features, _tensor_like(window, features))
        label = torch.fft.rfft2(_tensor_like(circular_gaussian_label(height, width, center[0], center[1], sigma),
                                             features))
        return label.conj()[None] * spectrum, (spectrum.real.square() + spectrum.imag.square()).sum(dim=0)

    def fit(self, features, center: Tuple[float, float], size: Tuple[float, float], sigma: float) -> None:
        """Start from one sample (the first frame); later responses are relative to its peak."""
        self.numerator, self.denominator = self._sample(features, center, size, sigma)
        self.reference = 1.0
        self.reference = float(np.max(self.response(features))) or 1.0

    def update(self, features, center: Tuple[float, float], size: Tuple[float, float], sigma: float) -> None:
        """Blend in a new sample with the learning rate."""
        if self.numerator is None:
            raise RuntimeError("fit() before update()")
        numerator, denominator = self._sample(features, center, size, sigma)
        rate = self.learning_rate
        self.numerator = (1 - rate) * self.numerator + rate * numerator
        self.denominator = (1 - rate) * self.denominator + rate * denominator

    def response(self, features) -> np.ndarray:
        """Response map (H, W) of search ``features`` (windowed over the whole map), as numpy."""
        if self.numerator is None:
            raise RuntimeError("fit() before response()")
        features = torch.as_tensor(features, dtype=torch.float32)
        height, width = features.shape[-2:]
        if self._search_window is None or self._search_window.shape != (height, width):
            self._search_window = _tensor_like(np.outer(np.hanning(height), np.hanning(width)), features)
        spectrum = self._spectrum(features, self._search_window)
        lam = self.regularisation * float(self.denominator.mean())
        combined = (self.numerator.conj() * spectrum).sum(dim=0) / (self.denominator + lam)
        return torch.fft.irfft2(combined, s=(height, width)).cpu().numpy().astype(np.float64) / self.reference


def _tensor_like(array: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(array, dtype=torch.float32, device=like.device)
