"""Size policies: how the tracker's box size follows the target after the network's step.

The published tracker takes the size from the network's box, smoothed (:class:`NetworkSize`,
the null policy). :class:`ScaleFilterSize` (``TrackerParams.scale_filter`` > 0, not published)
adds a scale estimate learnt from the video itself: DSST's scale filter (Danelljan et al.,
"Accurate scale estimation for robust visual tracking", BMVC 2014), a one-dimensional correlation
filter over a pyramid of patches around the target, on hand-made gradient features, fitted on the
first frame and updated on every frame. On each frame it measures how far the target's size is
from the network's (smoothed) size, and ``weight`` of that factor is applied, in log space.

Convention (DSST's scale filter): ``n`` patches of the target's size times ``step ** k``,
``k = -(n - 1) / 2 .. (n - 1) / 2``, about the located centre, each resized to one model size;
their feature vectors ``x_k`` (d values each) times a Hann window over ``k``; a Gaussian label
``y`` over ``k`` peaked at ``k = 0``; per feature ``A_d = conj(Y) X_d`` and ``B = sum_d |X_d|^2``
(FFTs over ``k``), each later sample blended in at the learning rate; the response
``IFFT(sum_d conj(A_d) Z_d / (B + lambda))`` peaks at the scale the target has now. The
features are a 9-bin unsigned gradient-orientation histogram and the mean intensity per 4 x 4
cell, each cell's histogram normalised (a light HOG); the peak is refined by a parabola.
"""

from __future__ import annotations

import math
from typing import Tuple

import cv2
import numpy as np

from hift.tracking.online import peak_position

SCALE_COUNT = 33  # patches in the pyramid (DSST's; 17 lag behind a steadily growing target)
SCALE_STEP = 1.02  # size ratio between neighbouring patches: 0.73-1.37 x in all
MODEL_AREA = 512  # pixels of the patch the features are computed on (DSST's scale model area)
CELL = 4  # pixels per feature cell
ORIENTATIONS = 9  # unsigned gradient-orientation bins
REGULARISATION = 0.01  # DSST's lambda


def model_size(width: float, height: float, area: float = MODEL_AREA) -> Tuple[int, int]:
    """(width, height) of the feature patch: the target's aspect at ``area`` pixels, each side a
    multiple of ``CELL`` and at least two cells."""
    aspect = max(width, 1.0) / max(height, 1.0)
    model_width = math.sqrt(area * aspect)
    model_height = area / model_width
    return tuple(max(2 * CELL, int(round(side / CELL)) * CELL) for side in (model_width, model_height))


def gradient_features(patches: np.ndarray) -> np.ndarray:
    """(n, d) features of ``n`` grayscale patches (n, H, W) with H and W multiples of ``CELL``:
    per 4 x 4 cell, the gradient magnitude binned into ``ORIENTATIONS`` unsigned orientations
    (the histogram L2-normalised) and the cell's mean intensity (0..1)."""
    patches = np.asarray(patches, dtype=np.float32) / 255.0
    count, height, width = patches.shape
    grad_y, grad_x = np.gradient(patches, axis=(1, 2))
    # OpenCV's vectorised polar form (its angle is good to about 0.3 degrees, far inside a bin)
    magnitude, angle = cv2.cartToPolar(grad_x.reshape(count * height, width), grad_y.reshape(count * height, width))
    magnitude = magnitude.reshape(patches.shape)
    # angle in [0, 2 pi): its bin of the unsigned orientation (angle mod pi)
    bins = (angle.reshape(patches.shape) * (ORIENTATIONS / np.pi)).astype(np.int64) % ORIENTATIONS
    rows, cols = height // CELL, width // CELL
    cell_index = (np.arange(height)[:, None] // CELL) * cols + np.arange(width)[None, :] // CELL
    patch_index = np.arange(count)[:, None, None] * (rows * cols)
    histogram = np.bincount(((patch_index + cell_index) * ORIENTATIONS + bins).ravel(), weights=magnitude.ravel(),
                            minlength=count * rows * cols * ORIENTATIONS)
    histogram = histogram.reshape(count, rows, cols, ORIENTATIONS).astype(np.float32)
    histogram /= np.linalg.norm(histogram, axis=-1, keepdims=True) + 1e-4
    intensity = patches.reshape(count, rows, CELL, cols, CELL).sum(axis=4).sum(axis=2)[..., None] / CELL ** 2
    return np.concatenate([histogram, intensity], axis=-1).reshape(count, -1)


def _region(image: np.ndarray, x0: int, y0: int, side_x: int, side_y: int) -> np.ndarray:
    """``image[y0:y0 + side_y, x0:x0 + side_x]``, the image's border replicated past its edge."""
    height, width = image.shape[:2]
    if x0 >= 0 and y0 >= 0 and x0 + side_x <= width and y0 + side_y <= height:
        return image[y0:y0 + side_y, x0:x0 + side_x]
    xs = np.clip(np.arange(x0, x0 + side_x), 0, width - 1)
    ys = np.clip(np.arange(y0, y0 + side_y), 0, height - 1)
    return image[np.ix_(ys, xs)]


def scale_pyramid(frame: np.ndarray, center, size, factors: np.ndarray, patch_size: Tuple[int, int]) -> np.ndarray:
    """(n, h, w) uint8 grayscale patches of ``frame`` (H, W) gray or (H, W, 3) BGR, of ``size``
    (w, h) x each factor about ``center`` (x, y), each resized to ``patch_size`` (w, h); the
    frame's border is replicated past its edge. Only the largest patch's region (with a cell of
    margin) is converted to gray, and a target much larger than the patch is first shrunk once,
    by area averaging, to twice the patch's resolution, so that each patch costs as little as a
    small target's."""
    side_x = int(math.ceil(size[0] * factors[-1])) + 2 * CELL
    side_y = int(math.ceil(size[1] * factors[-1])) + 2 * CELL
    x0 = int(math.floor(center[0] - (side_x - 1) / 2))
    y0 = int(math.floor(center[1] - (side_y - 1) / 2))
    region = _region(frame, x0, y0, side_x, side_y)
    if region.ndim == 3:
        region = cv2.cvtColor(np.ascontiguousarray(region), cv2.COLOR_BGR2GRAY)
    center = (center[0] - x0, center[1] - y0)
    shrink = min(1.0, 2 * patch_size[0] / (size[0] * factors[-1]), 2 * patch_size[1] / (size[1] * factors[-1]))
    if shrink < 1.0:
        shrunk_size = (max(2, int(round(side_x * shrink))), max(2, int(round(side_y * shrink))))
        region = cv2.resize(region, shrunk_size, interpolation=cv2.INTER_AREA)
        scale_x, scale_y = shrunk_size[0] / side_x, shrunk_size[1] / side_y
        # region pixel -> shrunk pixel (pixel centres at integer + 0.5 in both)
        center = ((center[0] + 0.5) * scale_x - 0.5, (center[1] + 0.5) * scale_y - 0.5)
        size = (size[0] * scale_x, size[1] * scale_y)
    patches = np.empty((len(factors), patch_size[1], patch_size[0]), dtype=np.uint8)
    for i, factor in enumerate(factors):
        side_x = max(2, int(round(size[0] * factor)))
        side_y = max(2, int(round(size[1] * factor)))
        x0 = int(math.floor(center[0] - (side_x - 1) / 2 + 0.5))
        y0 = int(math.floor(center[1] - (side_y - 1) / 2 + 0.5))
        shrinking = side_x > patch_size[0] and side_y > patch_size[1]
        patches[i] = cv2.resize(_region(region, x0, y0, side_x, side_y), patch_size,
                                interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    return patches


class ScaleFilter:
    """DSST's scale filter (the module docstring gives the convention) on one target."""

    def __init__(self, learning_rate: float, count: int = SCALE_COUNT, step: float = SCALE_STEP,
                 regularisation: float = REGULARISATION):
        if count < 3 or count % 2 == 0:
            raise ValueError(f"the scale pyramid needs an odd count of at least 3 patches, got {count}")
        self.learning_rate = learning_rate
        self.regularisation = regularisation
        self.step = step
        self.offsets = np.arange(count) - (count - 1) / 2
        self.factors = step ** self.offsets
        # DSST's label width: sigma = count / sqrt(33) / 4 scale steps
        self.sigma = count / math.sqrt(33) / 4
        self.window = np.hanning(count)[:, None]
        self.patch_size = (2 * CELL, 2 * CELL)
        self.numerator = None
        self.denominator = None

    def spectrum(self, frame: np.ndarray, center, size) -> np.ndarray:
        """FFT over the scales of the windowed features of the pyramid about ``center`` at ``size``."""
        features = gradient_features(scale_pyramid(frame, center, size, self.factors, self.patch_size))
        return np.fft.fft(features * self.window, axis=0)

    def fit(self, frame: np.ndarray, center, size) -> None:
        """Start from the first frame: ``size`` (w, h) sets the patches' aspect and model size."""
        self.patch_size = model_size(size[0], size[1])
        self.numerator = None
        self.learn(self.spectrum(frame, center, size))

    def learn(self, spectrum: np.ndarray, target_offset: float = 0.0) -> None:
        """Blend in a pyramid's ``spectrum`` whose target lies ``target_offset`` scale steps from
        its middle patch (the label peaks there)."""
        label = np.exp(-0.5 * ((self.offsets - target_offset) / self.sigma) ** 2)
        numerator = np.conj(np.fft.fft(label))[:, None] * spectrum
        denominator = (spectrum.real ** 2 + spectrum.imag ** 2).sum(axis=1)
        if self.numerator is None:
            self.numerator, self.denominator = numerator, denominator
        else:
            rate = self.learning_rate
            self.numerator = (1 - rate) * self.numerator + rate * numerator
            self.denominator = (1 - rate) * self.denominator + rate * denominator

    def response(self, spectrum: np.ndarray) -> np.ndarray:
        """The filter's response per patch of a pyramid's ``spectrum``; on the learnt sample itself
        it is the label, peaked at the middle patch."""
        if self.numerator is None:
            raise RuntimeError("fit() before response()")
        combined = (np.conj(self.numerator) * spectrum).sum(axis=1) / (self.denominator + self.regularisation)
        return np.fft.ifft(combined).real

    def target_offset(self, spectrum: np.ndarray) -> float:
        """Scale steps from the pyramid's middle patch to the target's scale: the response's peak,
        refined between patches."""
        _, position = peak_position(self.response(spectrum)[None, :])
        return float(position - (len(self.factors) - 1) / 2)

    def estimate(self, frame: np.ndarray, center, size) -> float:
        """The factor by which the target's size differs from ``size``."""
        return float(self.step ** self.target_offset(self.spectrum(frame, center, size)))


class NetworkSize:
    """The published policy: the network's smoothed size stands."""

    def start(self, frame: np.ndarray, center: np.ndarray, size: np.ndarray) -> None:
        pass

    def refine(self, frame: np.ndarray, center: np.ndarray, network_size: np.ndarray) -> np.ndarray:
        return network_size


class ScaleFilterSize:
    """Corrects the network's size by ``weight`` of the scale filter's factor (``network x factor **
    weight``, the geometric blend of the two sizes) and keeps the filter learning."""

    def __init__(self, weight: float, learning_rate: float):
        self.weight = weight
        self.filter = ScaleFilter(learning_rate)

    def start(self, frame: np.ndarray, center: np.ndarray, size: np.ndarray) -> None:
        self.filter.fit(frame, center, size)

    def refine(self, frame: np.ndarray, center: np.ndarray, network_size: np.ndarray) -> np.ndarray:
        """The size of this frame: the network's, times the filter's factor about the located
        ``center`` to the power ``weight``; the filter then learns it as the target's size."""
        network_size = np.asarray(network_size, dtype=np.float64)
        spectrum = self.filter.spectrum(frame, center, network_size)
        offset = self.weight * self.filter.target_offset(spectrum)
        # DSST learns from a pyramid about the new size; this one, about the network's, holds the
        # target ``offset`` steps from its middle, which the label says instead (one pyramid a frame)
        self.filter.learn(spectrum, offset)
        return network_size * self.filter.step ** offset


def size_policy_for(params) -> "NetworkSize | ScaleFilterSize":
    """The policy ``params`` ask for: the scale filter when ``scale_filter`` > 0, else the network's size."""
    if params.scale_filter > 0:
        return ScaleFilterSize(params.scale_filter, params.scale_filter_lr)
    return NetworkSize()
