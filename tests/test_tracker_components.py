"""The tracker's additions to the published algorithm, each on its own: the online-filter locator
and the template policies (hift.tracking.locator, hift.tracking.template)."""

import numpy as np
import torch

from hift.tracking.backend import TrackerBackend
from hift.tracking.locator import FEATURE_STRIDE, Choice, NetworkLocator, OnlineFilterLocator
from hift.tracking.params import TrackerParams
from hift.tracking.template import BlendedTemplate, FixedTemplate
from hift.tracking.tracker import HiFTTracker


def _blob_levels(row, col, size=36, channels=4, seed=0):
    """One level (1, C, size, size) holding a textured 6 x 6 blob whose top-left cell is (row, col)."""
    rng = np.random.default_rng(seed)
    blob = rng.normal(size=(channels, 6, 6)).astype(np.float32) * 3
    level = rng.normal(size=(1, channels, size, size)).astype(np.float32) * 0.05
    level[0, :, row:row + 6, col:col + 6] += blob
    return [torch.from_numpy(level)]


def test_locator_moves_to_the_shifted_target_and_takes_the_size_of_that_cell():
    params = TrackerParams(online_filter=1)
    locator = OnlineFilterLocator(params, feature_origin=None)
    scale = 0.5  # crop pixels per frame pixel
    center, size = np.array([100.0, 80.0]), np.array([96.0, 96.0])  # the blob: 48 crop pixels
    locator.start(lambda: (_blob_levels(15, 15), scale), center, size)  # blob centred on the 36 x 36 map
    boxes = np.tile(np.arange(121, dtype=np.float64), (4, 1))  # a box per cell, numbered
    network = Choice(60, boxes[:, 60] / scale, 0.9)
    choice = locator.locate(_blob_levels(15, 19), boxes, scale, network)  # 4 cells to the right
    np.testing.assert_allclose(choice.box[:2], [4 * FEATURE_STRIDE / scale, 0], atol=0.5 * FEATURE_STRIDE / scale)
    assert choice.cell == 62  # 32 crop pixels right of the centre cell (60): two 16-pixel grid cells
    np.testing.assert_array_equal(choice.box[2:], boxes[2:, 62] / scale)
    assert 0.5 < choice.confidence <= 1.5


def test_locator_without_a_peak_keeps_the_network_choice_and_learns_nothing():
    locator = OnlineFilterLocator(TrackerParams(online_filter=1), feature_origin=None)
    locator.start(lambda: (_blob_levels(15, 15), 1.0), np.array([50.0, 50.0]), np.array([20.0, 20.0]))
    numerator = locator.filter.numerator.clone()
    network = Choice(7, np.array([1.0, 2.0, 3.0, 4.0]), 0.8)
    blank = [torch.zeros(1, 4, 36, 36)]
    choice = locator.locate(blank, np.zeros((4, 121)), 1.0, network)
    assert (choice.cell, choice.confidence) == (7, 0.0) and choice.box is network.box
    locator.learn(np.array([50.0, 50.0]), np.array([50.0, 50.0]), np.array([20.0, 20.0]), 1.0)
    assert torch.equal(locator.filter.numerator, numerator)


class _Recorder(TrackerBackend):
    """Records (template crop shape, weight) per blend: its template features are ones and the
    first template zeros, so that the blend it is handed holds the weight."""

    name = "recorder"

    def __init__(self):
        self.blends, self._crops = [], []

    def template(self, patch):
        self._crops.append(patch.shape)
        return [np.ones((1, 2, 3, 3))]

    def set_template(self, features):
        self.blends.append((self._crops[-1], float(features[0].flat[0])))

    def predict(self, patch, with_features=False):
        raise AssertionError("not used")


def test_blended_template_blends_every_n_frames_and_fixed_never():
    frame = np.zeros((120, 160, 3), np.uint8)
    args = (frame, np.array([80.0, 60.0]), np.array([30.0, 20.0]), np.zeros(3))
    blended, backend = BlendedTemplate(TrackerParams(template_update=0.3, template_update_every=4)), _Recorder()
    blended.start([np.zeros((1, 2, 3, 3))])
    for _ in range(9):
        blended.after_update(backend, *args)
    assert backend.blends == [((127, 127, 3), 0.3)] * 2  # after frames 4 and 8
    fixed, backend = FixedTemplate(), _Recorder()
    for _ in range(9):
        fixed.after_update(backend, *args)
    assert backend.blends == []


def test_published_parameters_compose_no_additions():
    from hift.models.hift import build_model

    tracker = HiFTTracker(build_model().eval(), TrackerParams(), device="cpu")
    tracker.init(np.zeros((120, 160, 3), np.uint8), (60, 50, 30, 20))
    assert isinstance(tracker.locator, NetworkLocator) and isinstance(tracker.template_policy, FixedTemplate)
