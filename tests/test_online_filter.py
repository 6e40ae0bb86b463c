"""The online correlation filter (``hift.tracking.online``) and the tracker that locates with it."""

import numpy as np
import pytest
import torch

from conftest import backends_of
from hift.tracking.online import (CorrelationFilter, circular_gaussian_label, peak_position, raised_cosine,
                                  stack_levels)
from hift.tracking.tracker import HiFTTracker, TrackerParams


def test_label_peaks_at_its_centre_and_wraps_around():
    label = circular_gaussian_label(20, 16, 0.0, 0.0, 2.0)
    assert label[0, 0] == 1.0 and label.argmax() == 0
    assert label[19, 0] == pytest.approx(label[1, 0]) and label[0, 15] == pytest.approx(label[0, 1])
    assert label[1, 0] == pytest.approx(np.exp(-1 / 8))


def test_raised_cosine_is_one_at_the_centre_and_zero_beyond_half_its_width():
    window = raised_cosine(20, 10.0, 6.0)
    assert window[10] == 1.0 and window[9] == pytest.approx(np.cos(np.pi / 6) ** 2)
    assert np.all(window[:8] == 0) and np.all(window[13:] == 0)


def test_peak_position_refines_a_parabola_exactly_and_leaves_borders_alone():
    cols = np.arange(12, dtype=np.float64)
    image = -(cols[None, :] - 6.3) ** 2 - 2 * (cols[:, None] - 4.8) ** 2  # peak at row 4.8, col 6.3
    row, col = peak_position(image)
    assert row == pytest.approx(4.8) and col == pytest.approx(6.3)
    border = -(cols[None, :] - 0.2) ** 2 + 0 * cols[:, None]
    assert peak_position(border)[1] == 0.0


def _features(seed=0, channels=8, size=32):
    return np.random.default_rng(seed).standard_normal((channels, size, size)).astype(np.float32)


def test_filter_finds_its_training_target_and_follows_it_when_it_moves():
    features = _features()
    dcf = CorrelationFilter(regularisation=0.01, learning_rate=0.02, mask=1.5)
    dcf.fit(features, (14.0, 17.0), (6.0, 6.0), sigma=1.5)
    response = dcf.response(features)
    assert np.unravel_index(response.argmax(), response.shape) == (14, 17)
    assert response.max() == pytest.approx(1.0)  # relative to the first sample's peak
    moved = np.roll(features, (3, -4), axis=(1, 2))  # the scene shifted by 3 rows, -4 columns
    assert np.unravel_index(dcf.response(moved).argmax(), response.shape) == (17, 13)


def test_filter_learns_the_target_not_the_background():
    """Why the training window covers only the target: the background stays, the target moves;
    the filter must follow the target (a whole-crop window would answer where it was)."""
    rng = np.random.default_rng(1)
    background = rng.standard_normal((8, 36, 36)).astype(np.float32)
    target = rng.standard_normal((8, 6, 6)).astype(np.float32)

    def scene(row, col):
        frame = background.copy()
        frame[:, row - 3:row + 3, col - 3:col + 3] = target
        return frame

    def column_found(mask):
        dcf = CorrelationFilter(mask=mask)
        dcf.fit(scene(18, 18), (17.5, 17.5), (6.0, 6.0), sigma=1.5)
        response = dcf.response(scene(18, 22))  # the target moved 4 columns
        return np.unravel_index(response.argmax(), response.shape)[1]

    assert abs(column_found(1.5) - 21.5) <= 1
    assert abs(column_found(100.0) - 17.5) <= 1  # trained on the whole crop: stays with the background


def test_update_is_a_running_average_of_the_samples():
    first, second = _features(1), _features(2)
    frozen = CorrelationFilter(learning_rate=0.0)
    frozen.fit(first, (10.0, 10.0), (5.0, 5.0), 1.0)
    numerator = frozen.numerator.clone()
    frozen.update(second, (12.0, 9.0), (5.0, 5.0), 1.0)
    assert torch.equal(frozen.numerator, numerator)

    replaced, fresh = CorrelationFilter(learning_rate=1.0), CorrelationFilter()
    replaced.fit(first, (10.0, 10.0), (5.0, 5.0), 1.0)
    replaced.update(second, (12.0, 9.0), (5.0, 5.0), 1.0)
    fresh.fit(second, (12.0, 9.0), (5.0, 5.0), 1.0)
    torch.testing.assert_close(replaced.numerator, fresh.numerator)
    torch.testing.assert_close(replaced.denominator, fresh.denominator)
    with pytest.raises(RuntimeError):
        CorrelationFilter().update(first, (1.0, 1.0), (2.0, 2.0), 1.0)


def test_stack_levels_takes_tensors_and_arrays():
    levels = [torch.ones(1, 2, 4, 4), np.zeros((1, 3, 4, 4), np.float32)]
    stacked = stack_levels(levels)
    assert stacked.shape == (5, 4, 4) and stacked.dtype == torch.float32 and stacked[:2].min() == 1
    assert stacked[2:].abs().max() == 0


def test_stack_levels_crops_levels_of_different_sizes_about_their_centres():
    large = torch.arange(36.0).reshape(1, 1, 6, 6)
    small = torch.zeros(1, 1, 4, 4)
    stacked = stack_levels([large, small])
    assert stacked.shape == (2, 4, 4)
    assert torch.equal(stacked[0], large[0, 0, 1:5, 1:5])


def test_online_filter_runs_on_the_published_alexnet_model():
    from hift.models.hift import build_model

    torch.manual_seed(0)
    images, boxes = _moving_patch_clip(frames=3)
    tracker = HiFTTracker(build_model().eval(), TrackerParams(online_filter=1), device="cpu")
    tracker.init(images[0], boxes[0])
    for image in images[1:]:
        box, confidence = tracker.update(image)
        assert all(np.isfinite(box)) and np.isfinite(confidence)
    assert tracker.locator.filter.numerator.shape[-2:] == (26, 14)  # AlexNet's smallest level, 26 x 26
    # no origin declared: the map is taken as centred on the crop
    assert tracker.backend.feature_origin is None
    np.testing.assert_array_equal(tracker.locator.crop_centre_cell((26, 26)), [12.5, 12.5])


def _moving_patch_clip(frames=12, step=(5, 3)):
    """A textured 40 x 30 patch moving over a textured background, and its true boxes."""
    rng = np.random.default_rng(7)
    background = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    patch = np.kron(rng.integers(0, 256, (8, 10, 3)), np.ones((4, 4, 1))).astype(np.uint8)[:30, :40]
    images, boxes = [], []
    for index in range(frames):
        x, y = 80 + step[0] * index, 90 + step[1] * index
        image = background.copy()
        image[y:y + 30, x:x + 40] = patch
        images.append(image)
        boxes.append((x, y, 40, 30))
    return images, np.array(boxes, dtype=np.float64)


@pytest.fixture(scope="module")
def shipped_model():
    # the shipped model whose tracker uses the filter (stride-8 levels, MODEL.md)
    from hift.io.checkpoint import load_model, shipped_weights_path

    if shipped_weights_path("lite0") is None:
        pytest.skip("this build ships no EfficientNet-Lite0 model")
    return load_model(shipped_weights_path("lite0"), device="cpu")


def test_tracker_with_the_online_filter_follows_a_moving_target(shipped_model):
    images, boxes = _moving_patch_clip()
    tracker = HiFTTracker(shipped_model, TrackerParams(online_filter=1), device="cpu")
    tracker.init(images[0], boxes[0])
    for image, truth in zip(images[1:], boxes[1:]):
        box, confidence = tracker.update(image)
        centre_error = np.hypot(box[0] + box[2] / 2 - truth[0] - 20, box[1] + box[3] / 2 - truth[1] - 15)
        assert centre_error < 4.0 and 0 < confidence <= 1.5


def test_backends_locate_alike_with_the_online_filter(shipped_model, tmp_path):
    images, boxes = _moving_patch_clip(frames=6)
    tracks = {}
    for name, backend in backends_of(shipped_model, tmp_path):
        assert backend.feature_origin == shipped_model.backbone.search_feature_origin == 8.0
        tracker = HiFTTracker(params=TrackerParams(online_filter=1), backend=backend)
        tracker.init(images[0], boxes[0])
        tracks[name] = np.array([tracker.update(image)[0] for image in images[1:]])
    for name in ("fused", "onnxruntime"):
        np.testing.assert_allclose(tracks[name], tracks["eager"], atol=0.05)


def test_published_parameters_leave_the_online_filter_off():
    assert TrackerParams().online_filter == 0


def test_a_blank_frame_neither_moves_the_filter_nor_teaches_it(shipped_model):
    images, boxes = _moving_patch_clip(frames=4)
    tracker = HiFTTracker(shipped_model, TrackerParams(online_filter=1), device="cpu")
    tracker.init(images[0], boxes[0])
    tracker.update(images[1])
    numerator = tracker.locator.filter.numerator.clone()
    box, confidence = tracker.update(np.zeros_like(images[0]))
    assert confidence == 0.0 and all(np.isfinite(box))
    assert torch.equal(tracker.locator.filter.numerator, numerator)
