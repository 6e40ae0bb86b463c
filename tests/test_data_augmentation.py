"""Training crops use the tracker's crop geometry; augmentation moves pixels and box together."""

import cv2
import numpy as np
import pytest

from hift.data.augmentation import Augmentation, crop_affine, crop_transform, map_box, pad_values_of
from hift.tracking.crop import context_size, crop_patch, crop_window


@pytest.fixture(scope="module")
def texture():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur((rng.random((300, 400, 3)) * 255).astype(np.uint8), (0, 0), 3)
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX)


CASES = [((200.3, 150.7), 150, 287), ((20.0, 30.0), 100, 127), ((390.0, 10.0), 301, 287), ((100.5, 99.5), 60, 127)]


@pytest.mark.parametrize("center,side,out", CASES)
def test_unaugmented_crop_is_the_tracker_crop(texture, center, side, out):
    pad = pad_values_of(texture)
    expected = crop_patch(texture, center, out, side, pad)
    crop, _ = crop_affine(texture, center, side, out, pad)
    np.testing.assert_array_equal(crop, expected)
    # the full augmentation path with everything off is the same crop
    w = h = side / 2.0
    box = (center[0] - (w - 1) / 2, center[1] - (h - 1) / 2, w, h)
    patch, _ = Augmentation()(texture, box, side, out, pad, np.random.default_rng(0))
    np.testing.assert_array_equal(patch, expected.astype(np.float32))


@pytest.mark.parametrize("center,side,out", CASES)
def test_affine_warp_has_the_tracker_geometry(texture, center, side, out):
    # An (imperceptibly) stretched window goes through cv2.warpAffine instead of crop_patch: the
    # pixel map must be the same, up to OpenCV's fixed-point rounding; only the outermost pixels
    # differ when upsampling (cv2.resize replicates the patch border, the warp sees the neighbours).
    pad = pad_values_of(texture)
    expected = crop_patch(texture, center, out, side, pad).astype(np.int32)
    crop, _ = crop_affine(texture, center, side, out, pad, scale=(1.0 + 1e-9, 1.0))
    diff = np.abs(crop.astype(np.int32) - expected)
    assert diff[2:-2, 2:-2].max() <= 1
    assert diff.mean() < 0.25


def test_transform_maps_window_centre_to_crop_centre():
    # The tracker's window starts at floor(c - (S + 1) / 2 + 0.5) = floor(c - S / 2), so its centre
    # x0 + (S - 1) / 2 lies 0.5..1.5 px before c; that centre, not c, lands on crop pixel 143,
    # and the target box is mapped through the same transform (so labels see where it really is).
    center, side = (100.0, 50.25), 101
    x0, y0 = crop_window(center, side)
    assert (x0, y0) == (49, -1)  # floor(49.5), floor(-0.25)
    t = crop_transform(center, side, 287)
    k = 287 / side
    assert t.kx == pytest.approx(k) and t.ky == pytest.approx(k)
    assert t.kx * (x0 + (side - 1) / 2) + t.bx == pytest.approx(143.0)
    assert t.ky * (y0 + (side - 1) / 2) + t.by == pytest.approx(143.0)
    assert t.kx * x0 + t.bx == pytest.approx(0.5 * k - 0.5)  # cv2.resize's pixel-centre rule
    box = map_box((90.0, 40.25, 21.0, 21.0), t)  # centre (100, 50.25), 21 px
    assert (box[0] + box[2]) / 2 == pytest.approx(143.0 + k * (center[0] - (x0 + 50)))
    assert box[2] - box[0] == pytest.approx(21 * k)


def _bright_extent(patch):
    ys, xs = np.nonzero(patch[:, :, 1] > 127)
    return xs.min(), ys.min(), xs.max(), ys.max()


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("flip", [0.0, 1.0])
def test_box_follows_pixels_under_shift_scale_flip(seed, flip):
    image = np.zeros((360, 480, 3), np.uint8)
    box = (201.0, 151.0, 60.0, 30.0)  # pixels 201..260 x 151..180
    image[151:181, 201:261] = 255
    s_z = context_size(box[2], box[3])
    side = round(s_z * 287 / 127)
    aug = Augmentation(shift=64, scale=0.18, flip=flip)
    patch, corners = aug(image, box, side, 287, pad_values_of(image), np.random.default_rng(seed))
    x1, y1, x2, y2 = _bright_extent(patch)
    # a pixel is bright when its centre falls inside the mapped edges: first/last bright pixel
    # within one pixel of the box corners
    assert abs(x1 - corners[0]) <= 1.0 and abs(x2 - corners[2]) <= 1.0
    assert abs(y1 - corners[1]) <= 1.0 and abs(y2 - corners[3]) <= 1.0
    # and the box was actually moved by the augmentation
    assert abs((corners[0] + corners[2]) / 2 - 143) > 0.5


def test_colour_blur_gray_keep_range_and_shape(texture):
    aug = Augmentation(color=1.0, blur=1.0)
    box = (150.0, 100.0, 50.0, 40.0)
    patch, _ = aug(texture, box, 127, 127, pad_values_of(texture), np.random.default_rng(3), gray=True)
    assert patch.shape == (127, 127, 3) and patch.dtype == np.float32
    assert patch.min() >= 0 and patch.max() <= 255
    # grayscale: channels equal up to the colour offset, which is one constant per channel
    centred = patch - patch.mean(axis=(0, 1))
    np.testing.assert_allclose(centred[..., 0], centred[..., 2], atol=1.0)
    a, _ = aug(texture, box, 127, 127, pad_values_of(texture), np.random.default_rng(3))
    b, _ = aug(texture, box, 127, 127, pad_values_of(texture), np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
