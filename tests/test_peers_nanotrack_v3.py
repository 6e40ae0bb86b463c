"""NanoTrack v3 as a peer: geometry of its output, the tracker on real footage, both backends."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from conftest import shared_path
from hift.errors import InputError
from hift.tracking import nanotrack_v3, peers
from test_peers import mean_iou, real_clip


def test_output_cells_and_boxes_follow_the_published_geometry():
    # cell j at crop pixel 16 j + 15, i.e. 16 (j - 7) from the centre pixel 127 of a 255 crop
    assert list(nanotrack_v3.cell_offsets()[[0, 7, 14]]) == [-112, 0, 112]
    distances = np.zeros((4, 15, 15))
    distances[:, 7, 9] = (10, 4, 30, 8)  # left, top, right, bottom of the cell at x = +32, y = 0
    cx, cy, w, h = nanotrack_v3.decode_boxes(distances)[:, 7 * 15 + 9]
    assert (cx, cy, w, h) == (32 + 10, 2, 40, 12)


def test_names_match_the_network_module():
    from hift.models.backbones import mobilenetv3

    assert peers.NANO3_WEIGHTS == mobilenetv3.WEIGHTS_FILE and peers.NANO3_ENV == mobilenetv3.WEIGHTS_ENV


@pytest.fixture(scope="module")
def v3_dir():
    return shared_path("peers", "nanotrack_v3")


def test_nano3_follows_a_real_target_in_both_backends(v3_dir, one_torch_thread):
    # measured 0.868 mean IoU over these 20 updates (Surfing06, DTB70 mini), scores near 1
    frames, truth = real_clip("Surfing06")
    boxes = {}
    for backend in peers.NANO3_BACKENDS:
        tracker = peers.create_peer("nano3", peers.PeerFiles(nano3_dir=v3_dir, nano3_backend=backend), threads=1)
        assert mean_iou(tracker, frames, truth) > 0.78, backend
        box, score = tracker.update(frames[-1])
        assert 0.5 < score <= 1
        boxes[backend] = box
    np.testing.assert_allclose(boxes["torch"], boxes["onnxruntime"], atol=0.05)


def test_nano3_restarts_on_init(v3_dir, one_torch_thread):
    frames, truth = real_clip("MountainBike6", 6)
    tracker = peers.create_peer("nano3", peers.PeerFiles(nano3_dir=v3_dir / peers.NANO3_WEIGHTS))
    first = [tracker.init(frames[0], truth[0]) or tracker.update(f) for f in frames[1:]]
    second = [tracker.init(frames[0], truth[0]) or tracker.update(f) for f in frames[1:]]
    assert first != [] and first == second
    tracker.init(frames[0][:, :, 0], truth[0])  # grayscale frames are converted
    assert len(tracker.update(frames[1][:, :, 0])[0]) == 4


def test_nano3_missing_files_are_clear_errors(v3_dir, monkeypatch, tmp_path):
    monkeypatch.setenv(peers.NANO3_ENV, str(tmp_path))
    with pytest.raises(InputError, match=f"no NanoTrack v3 weights file {tmp_path / peers.NANO3_WEIGHTS}"):
        peers.create_peer("nano3")
    shutil.copy(v3_dir / peers.NANO3_WEIGHTS, tmp_path)  # weights without the ONNX pair
    assert peers.create_peer("nano3").name == "nano3"
    with pytest.raises(InputError, match=f"no ONNX file {tmp_path / nanotrack_v3.BACKBONE_ONNX}"):
        peers.create_peer("nano3", peers.PeerFiles(nano3_backend="onnxruntime"))
    with pytest.raises(InputError, match="unknown backend"):
        peers.create_peer("nano3", peers.PeerFiles(nano3_backend="tensorrt"))
    with pytest.raises(InputError, match="before init"):
        peers.create_peer("nano3").update(np.zeros((32, 32, 3), np.uint8))
