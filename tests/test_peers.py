"""OpenCV peer trackers behind the init/update protocol."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_path
from hift.errors import InputError
from hift.tracking import peers


def moving_square(n=6, size=(160, 220)):
    """Textured frames with a bright textured square moving right by 3 px per frame."""
    rng = np.random.default_rng(0)
    background = rng.integers(0, 60, (*size, 3), dtype=np.uint8)
    patch = rng.integers(150, 255, (30, 30, 3), dtype=np.uint8)
    frames = []
    for i in range(n):
        frame = background.copy()
        frame[50:80, 40 + 3 * i: 70 + 3 * i] = patch
        frames.append(frame)
    return frames, (40.0, 50.0, 30.0, 30.0)


@pytest.mark.parametrize("name", [n for n in peers.PEERS if n != "nano"])
def test_each_peer_tracks_behind_the_protocol(name):
    frames, box = moving_square()
    tracker = peers.create_peer(name)
    assert tracker.name == name
    tracker.init(frames[0], box)
    for frame in frames[1:]:
        out, score = tracker.update(frame)
        assert len(out) == 4 and all(isinstance(v, float) for v in out)
        assert isinstance(score, float)
    # a box somewhere near the image, whatever the peer made of the motion
    assert -20 < out[0] < 220 and -20 < out[1] < 160


def test_csrt_follows_the_square():
    frames, box = moving_square(8)
    tracker = peers.create_peer("csrt")
    tracker.init(frames[0], box)
    for frame in frames[1:]:
        out, _ = tracker.update(frame)
    assert abs(out[0] - (40 + 3 * 7)) < 5 and abs(out[1] - 50) < 5


def test_nano_with_the_shared_onnx_files():
    folder = shared_path("peers", "nanotrack_v2")
    frames, box = moving_square(8)
    tracker = peers.create_peer("nano", folder / peers.NANO_BACKBONE, folder / peers.NANO_NECKHEAD)
    tracker.init(frames[0], box)
    for frame in frames[1:]:
        out, score = tracker.update(frame)
    assert abs(out[0] - (40 + 3 * 7)) < 6 and 0 <= score <= 1


def test_nano_default_folder_and_env(monkeypatch, tmp_path):
    shared_path("peers", "nanotrack_v2")
    monkeypatch.delenv(peers.NANO_ENV, raising=False)
    assert peers.default_nanotrack_dir().name == "nanotrack_v2"
    monkeypatch.setenv(peers.NANO_ENV, str(tmp_path))
    with pytest.raises(InputError, match="no ONNX file"):
        peers.create_peer("nano")


def test_lost_target_keeps_the_last_box():
    frames, box = moving_square()
    tracker = peers.create_peer("kcf")
    tracker.init(frames[0], box)

    class Lost:
        def update(self, frame):
            return False, (0, 0, 0, 0)

    tracker._tracker = Lost()
    assert tracker.update(frames[1]) == ((40.0, 50.0, 30.0, 30.0), 0.0)


def test_missing_peer_and_bad_input(monkeypatch):
    import cv2

    monkeypatch.delattr(cv2.legacy, "TrackerTLD_create")
    with pytest.raises(InputError, match="lacks"):
        peers.create_peer("tld")
    assert peers.available_peers()["tld"] is False
    with pytest.raises(InputError, match="unknown peer"):
        peers.create_peer("siamrpn")
    tracker = peers.create_peer("mosse")
    with pytest.raises(InputError, match="before init"):
        tracker.update(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="size"):
        tracker.init(np.zeros((10, 10, 3), np.uint8), (1, 1, 0, 5))
