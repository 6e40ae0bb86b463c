"""Crops for training pairs with the tracker's geometry, and the published augmentation.

Coordinates are pixel indices: pixel (i, j) of an image has its centre at x = j, y = i, so a box
(x, y, w, h) covers the pixel edges x - 0.5 .. x + w - 0.5 and its centre is x + (w - 1) / 2, the
centre the tracker uses.

The tracker cuts a square of an integer side S whose first pixel is
floor(c - (S + 1) / 2 + 0.5) and resizes it with ``cv2.resize`` (bilinear), which maps output
pixel u to source x0 - 0.5 + (u + 0.5) * S / out (:func:`hift.tracking.crop.crop_patch`).
:func:`crop_affine` is the same map written as one affine warp, so it can also stretch the window
(scale augmentation, independently in x and y) and move it by sub-pixel amounts (shift
augmentation). With no scale and no shift it calls the tracker's ``crop_patch`` itself, so an
unaugmented training crop is bit-for-bit the crop the tracker cuts. The same affine map carries the
target box onto the crop (:func:`map_box`), so labels and pixels always agree.

The augmentation follows the published pysot/HiFT training (``Augmentation`` in its dataset code):
scale jitter 1 + U(-1, 1) * scale per axis, shift U(-1, 1) * shift output pixels per axis, the
PCA colour offset (AlexNet-style lighting noise, one offset per crop), a random cross-shaped blur
kernel of odd size 5..45, horizontal flip, and grayscale. Differences, on purpose: the crop is cut
directly from the source image (pysot first cuts a 511 crop and then crops again, which
interpolates twice; the windows are the same), shifts are not clamped to a 511 crop, and pixel
values are clipped to 0..255 after colour jitter.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

from hift.tracking.crop import crop_patch, crop_window

# Colour-noise matrix of the published training (pysot ``Augmentation.rgbVar``): offsets in RGB are
# rgb_var @ N(0, I_3); it is applied to BGR images with the channel order reversed.
RGB_VAR = np.array([
    [-0.55919361, 0.98062831, -0.41940627],
    [1.72091413, 0.19879334, -1.82968581],
    [4.64467907, 4.73710203, 4.88324118],
], dtype=np.float64)
BLUR_KERNEL_SIZES = np.arange(5, 46, 2)


@dataclass(frozen=True)
class CropTransform:
    """Affine map from source pixel indices to crop pixel indices: u = kx * X + bx, v = ky * Y + by."""

    kx: float
    bx: float
    ky: float
    by: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.kx, 0.0, self.bx], [0.0, self.ky, self.by]], dtype=np.float64)


def pad_values_of(image: np.ndarray) -> np.ndarray:
    """Per-channel mean of an image, the value the tracker pads crops with."""
    return image.reshape(-1, image.shape[-1]).mean(axis=0)


def crop_transform(center: Sequence[float], crop_size: int, output_size: int,
                   scale: Tuple[float, float] = (1.0, 1.0), shift: Tuple[float, float] = (0.0, 0.0)) -> CropTransform:
    """The map of the tracker's crop of side ``crop_size`` around ``center`` resized to ``output_size``,
    with the window stretched by ``scale`` (x, y) about its centre and moved by ``shift`` (x, y)
    output pixels (at unit scale: ``shift * crop_size / output_size`` source pixels)."""
    x0, y0 = crop_window(center, int(crop_size))
    unit = crop_size / output_size
    out = []
    for first, factor, move in ((x0, scale[0], shift[0]), (y0, scale[1], shift[1])):
        middle = first + (crop_size - 1) / 2 + move * unit
        side = crop_size * factor
        left_edge = middle - side / 2
        k = output_size / side
        out += [k, -left_edge * k - 0.5]
    return CropTransform(out[0], out[1], out[2], out[3])


def crop_affine(image: np.ndarray, center: Sequence[float], crop_size: int, output_size: int,
                pad_values: np.ndarray, scale: Tuple[float, float] = (1.0, 1.0),
                shift: Tuple[float, float] = (0.0, 0.0)) -> Tuple[np.ndarray, CropTransform]:
    """Crop (output_size, output_size, C) uint8 and its :class:`CropTransform`.

    Without scale or shift this is exactly :func:`hift.tracking.crop.crop_patch`. Otherwise one
    ``cv2.warpAffine`` (bilinear) with the same pixel map, padding with ``pad_values`` truncated to
    uint8 as the tracker stores them.
    """
    crop_size = int(crop_size)
    transform = crop_transform(center, crop_size, output_size, scale, shift)
    if tuple(scale) == (1.0, 1.0) and tuple(shift) == (0.0, 0.0):
        return crop_patch(image, center, output_size, crop_size, pad_values), transform
    fill = np.asarray(pad_values, dtype=np.float64).astype(np.uint8)
    patch = cv2.warpAffine(image, transform.matrix(), (output_size, output_size), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(float(v) for v in fill))
    if patch.ndim == 2:
        patch = patch[:, :, None]
    return patch, transform


def map_box(box_xywh: Sequence[float], transform: CropTransform) -> np.ndarray:
    """Box (x, y, w, h) of the source image -> corners (x1, y1, x2, y2) on the crop.

    The corners are the mapped pixel edges x - 0.5 and x + w - 0.5, so the corner box's centre is
    the mapped centre x + (w - 1) / 2 and its width w * kx.
    """
    x, y, w, h = (float(v) for v in box_xywh)
    return np.array([
        transform.kx * (x - 0.5) + transform.bx,
        transform.ky * (y - 0.5) + transform.by,
        transform.kx * (x + w - 0.5) + transform.bx,
        transform.ky * (y + h - 0.5) + transform.by,
    ], dtype=np.float64)


def to_gray(image: np.ndarray) -> np.ndarray:
    """BGR -> gray -> BGR (three equal channels)."""
    return cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)


def color_offset(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Subtract one PCA lighting offset (RGB_VAR @ N(0, I), reversed to BGR) from a float image."""
    offset = (RGB_VAR @ rng.standard_normal(3))[::-1]
    return image - offset.astype(np.float32)


def random_blur(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Convolve with a random cross kernel: odd size n in 5..45, weight wx / n on the middle column and
    (1 - wx) / n on the middle row (a mix of horizontal and vertical motion blur)."""
    size = int(rng.choice(BLUR_KERNEL_SIZES))
    wx = float(rng.random())
    kernel = np.zeros((size, size), dtype=np.float32)
    middle = size // 2
    kernel[:, middle] += wx / size
    kernel[middle, :] += (1.0 - wx) / size
    return cv2.filter2D(image, -1, kernel)


def flip_box(box: np.ndarray, width: int) -> np.ndarray:
    """Corner box after a horizontal flip of an image ``width`` pixels wide."""
    x1, y1, x2, y2 = box
    return np.array([width - 1 - x2, y1, width - 1 - x1, y2], dtype=np.float64)


@dataclass
class Augmentation:
    """Augmentation of one crop (the published parameters are the defaults of
    :class:`hift.data.pairs.DataConfig`): ``shift`` in output pixels, ``scale`` relative, and the
    probabilities ``blur``, ``flip``, ``color``."""

    shift: float = 0.0
    scale: float = 0.0
    blur: float = 0.0
    flip: float = 0.0
    color: float = 0.0

    def __call__(self, image: np.ndarray, box_xywh: Sequence[float], crop_size: int, output_size: int,
                 pad_values: np.ndarray, rng: np.random.Generator, gray: bool = False,
                 center: Optional[Sequence[float]] = None,
                 stretch: Tuple[float, float] = (1.0, 1.0)) -> Tuple[np.ndarray, np.ndarray]:
        """Crop around the box centre (or ``center``) and augment.

        Returns the crop (output, output, 3) float32 BGR 0..255 and the box corners on it.
        ``stretch`` (x, y) multiplies the window's scale jitter: a pair's two crops stretched alike
        show its object with another aspect (:attr:`hift.data.pairs.DataConfig.pair_stretch`).
        Draw order (fixed, so a seed fixes the result): scale x, scale y, shift x, shift y,
        colour, blur, flip.
        """
        x, y, w, h = (float(v) for v in box_xywh)
        if center is None:
            center = (x + (w - 1) / 2, y + (h - 1) / 2)
        scale = (1.0, 1.0)
        shift = (0.0, 0.0)
        if self.scale:
            scale = (1.0 + (rng.random() * 2 - 1) * self.scale, 1.0 + (rng.random() * 2 - 1) * self.scale)
        if self.shift:
            shift = ((rng.random() * 2 - 1) * self.shift, (rng.random() * 2 - 1) * self.shift)
        scale = (scale[0] * stretch[0], scale[1] * stretch[1])
        patch, transform = crop_affine(image, center, crop_size, output_size, pad_values, scale, shift)
        box = map_box(box_xywh, transform)
        if gray:
            patch = to_gray(patch)
        patch = patch.astype(np.float32)
        if self.color and self.color > rng.random():
            patch = color_offset(patch, rng)
        if self.blur and self.blur > rng.random():
            patch = random_blur(patch, rng)
        if self.flip and self.flip > rng.random():
            patch = np.ascontiguousarray(patch[:, ::-1])
            box = flip_box(box, output_size)
        np.clip(patch, 0.0, 255.0, out=patch)
        return patch, box
