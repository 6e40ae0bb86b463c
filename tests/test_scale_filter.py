"""The scale filter (``hift.tracking.scale``, DSST's) and the tracker that corrects its size with it."""

import cv2
import numpy as np
import pytest

from hift.errors import InputError
from hift.tracking.scale import (CELL, NetworkSize, ScaleFilter, ScaleFilterSize, gradient_features, model_size,
                                 scale_pyramid, size_policy_for)
from hift.tracking.tracker import HiFTTracker, TrackerParams


def _growing_clip(frames=30, growth=1.025, seed=7):
    """A smooth-textured 40 x 30 target at the centre of a textured 480 x 360 frame, growing by
    ``growth`` a frame, and its true boxes."""
    rng = np.random.default_rng(seed)
    background = cv2.GaussianBlur(rng.integers(0, 256, (360, 480, 3), dtype=np.uint8), (0, 0), 2)
    target = cv2.GaussianBlur(rng.integers(0, 256, (30, 40, 3), dtype=np.uint8), (0, 0), 1.5)
    images, boxes = [], []
    for index in range(frames):
        width, height = int(round(40 * growth ** index)), int(round(30 * growth ** index))
        x, y = 240 - width // 2, 180 - height // 2
        image = background.copy()
        image[y:y + height, x:x + width] = cv2.resize(target, (width, height))
        images.append(image)
        boxes.append((x, y, width, height))
    return images, np.array(boxes, dtype=np.float64)


def test_model_size_keeps_the_aspect_at_about_512_pixels_in_whole_cells():
    width, height = model_size(80, 40)
    assert width % CELL == 0 and height % CELL == 0
    assert width / height == pytest.approx(2.0, rel=0.2) and 400 <= width * height <= 640
    assert min(model_size(1000, 5)) == 2 * CELL  # never fewer than two cells a side


def test_gradient_features_bin_a_vertical_edge_as_a_horizontal_gradient_and_ignore_brightness():
    patch = np.zeros((1, 16, 16), dtype=np.uint8)
    patch[:, :, 8:] = 200
    features = gradient_features(patch).reshape(4, 4, 10)
    histogram = features[..., :9]
    assert histogram[:, 1:3].sum() > 0 and np.argmax(histogram[:, 1:3].sum(axis=(0, 1))) == 0
    assert features[..., 9].max() == pytest.approx(200 / 255)
    brighter = gradient_features(np.clip(patch.astype(int) + 40, 0, 255).astype(np.uint8)).reshape(4, 4, 10)
    np.testing.assert_allclose(brighter[..., :9], histogram, atol=1e-6)


def test_the_pyramid_of_a_large_target_matches_resizing_each_patch_from_the_frame():
    rng = np.random.default_rng(0)
    gray = cv2.GaussianBlur(rng.integers(0, 256, (600, 800), dtype=np.uint8), (0, 0), 6)
    factors = 1.02 ** (np.arange(5) - 2.0)
    center, size, patch_size = (400.0, 300.0), (300.0, 200.0), (28, 20)
    shrunk = scale_pyramid(gray, center, size, factors, patch_size)  # shrinks the region once first
    for patch, factor in zip(shrunk, factors):
        side_x, side_y = int(round(size[0] * factor)), int(round(size[1] * factor))
        x0, y0 = int(np.floor(center[0] - (side_x - 1) / 2 + 0.5)), int(np.floor(center[1] - (side_y - 1) / 2 + 0.5))
        direct = cv2.resize(gray[y0:y0 + side_y, x0:x0 + side_x], patch_size, interpolation=cv2.INTER_AREA)
        assert np.abs(patch.astype(int) - direct.astype(int)).mean() < 2.0


def test_the_pyramid_replicates_the_border_past_the_frame_edge():
    gray = np.arange(100, dtype=np.uint8).reshape(10, 10)
    patches = scale_pyramid(gray, (0.0, 0.0), (8.0, 8.0), np.array([1.0]), (8, 8))
    assert patches.shape == (1, 8, 8) and patches[0, 0, 0] == 0 and patches[0, :3, :3].max() == 0


def test_on_its_training_sample_the_response_is_the_label():
    images, boxes = _growing_clip(frames=1)
    gray = cv2.cvtColor(images[0], cv2.COLOR_BGR2GRAY)
    scale_filter = ScaleFilter(0.025, regularisation=0.0)
    center = boxes[0][:2] + boxes[0][2:] / 2
    scale_filter.fit(gray, center, boxes[0][2:])
    label = np.exp(-0.5 * (scale_filter.offsets / scale_filter.sigma) ** 2)
    np.testing.assert_allclose(scale_filter.response(scale_filter.spectrum(gray, center, boxes[0][2:])), label,
                               atol=1e-9)
    assert scale_filter.estimate(gray, center, boxes[0][2:]) == pytest.approx(1.0)


def test_learning_with_the_label_moved_puts_the_response_peak_at_that_offset():
    # The policy learns from the pyramid about the network's size with the label at the target's
    # offset (not from a second pyramid about the new size): the sample then answers at that offset.
    scale_filter = ScaleFilter(0.025, count=9)
    spectrum = np.fft.fft(np.random.default_rng(1).standard_normal((9, 6)), axis=0)
    scale_filter.learn(spectrum, target_offset=2.0)
    response = scale_filter.response(spectrum)
    assert int(np.argmax(response)) == 4 + 2


def test_the_filter_follows_a_steadily_growing_target():
    images, boxes = _growing_clip()
    grays = [cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) for image in images]
    center = boxes[0][:2] + boxes[0][2:] / 2
    scale_filter = ScaleFilter(0.025)
    size = boxes[0][2:]
    scale_filter.fit(grays[0], center, size)
    for gray in grays[1:]:
        size = size * scale_filter.estimate(gray, center, size)
        scale_filter.learn(scale_filter.spectrum(gray, center, size))
    assert size[0] / boxes[-1][2] == pytest.approx(1.0, abs=0.05)  # 2.05 x the first frame's width


def test_the_size_policy_applies_its_weight_of_the_filters_factor():
    # A network that keeps the last size: the policy alone makes the box follow the growing
    # target, fully at weight 1, lagging behind at weight 0.5 (half the factor a frame).
    images, boxes = _growing_clip()
    center = boxes[0][:2] + boxes[0][2:] / 2
    ratios = {}
    for weight in (1.0, 0.5):
        policy = ScaleFilterSize(weight, 0.025)
        policy.start(images[0], center, boxes[0][2:])
        size = boxes[0][2:]
        for image in images[1:]:
            size = policy.refine(image, center, size)
        ratios[weight] = size[0] / boxes[-1][2]
    assert ratios[1.0] == pytest.approx(1.0, abs=0.05)
    assert 0.8 < ratios[0.5] < ratios[1.0] - 0.03


def test_parameters_choose_the_policy_and_check_its_ranges():
    assert isinstance(size_policy_for(TrackerParams()), NetworkSize)
    assert TrackerParams().scale_filter == 0  # not in the published tracker
    assert isinstance(size_policy_for(TrackerParams(scale_filter=0.5)), ScaleFilterSize)
    for overrides, needle in (({"scale_filter": 1.5}, "scale_filter must lie in [0, 1]"),
                              ({"scale_filter_lr": -0.1}, "scale_filter_lr must lie in [0, 1]")):
        with pytest.raises(InputError, match=needle.replace("[", r"\[").replace("]", r"\]")):
            TrackerParams().with_overrides(overrides, "--param")


@pytest.fixture(scope="module")
def shipped_model():
    from hift.io.checkpoint import load_model, shipped_weights_path

    if shipped_weights_path() is None:
        pytest.skip("this build ships no default model")
    return load_model(shipped_weights_path(), device="cpu")


def test_the_tracker_corrects_its_networks_size_with_the_filter(shipped_model):
    # The network's choice replaced by one that finds the true centre and keeps the last size (a
    # network blind to the growth): the tracker's box keeps the first size without the filter and
    # grows with the target with it, through update()'s smoothing and clipping.
    from hift.tracking.locator import Choice

    images, boxes = _growing_clip()
    areas = {}
    for weight in (0.0, 1.0):
        tracker = HiFTTracker(shipped_model, TrackerParams(scale_filter=weight), device="cpu")
        tracker.init(images[0], boxes[0])
        network_choice = tracker._network_choice
        for image, truth in zip(images[1:], boxes[1:]):
            def blind_to_size(cls1, cls2, cell_boxes, scale, truth=truth):
                score, penalty, choice = network_choice(cls1, cls2, cell_boxes, scale)
                offset = truth[:2] + truth[2:] / 2 - tracker.center
                return score, penalty, Choice(choice.cell, np.array([*offset, *tracker.size]), choice.confidence)

            tracker._network_choice = blind_to_size
            box, _ = tracker.update(image)
            assert all(np.isfinite(box))
        areas[weight] = box[2] * box[3] / (boxes[-1][2] * boxes[-1][3])
    assert areas[0.0] == pytest.approx(1 / 1.025 ** 58, rel=0.05)  # the first frame's size
    assert areas[1.0] == pytest.approx(1.0, abs=0.12)
