"""Peer trackers behind the init/update protocol: OpenCV's, NanoTrack v2/v3 and VitTrack."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import shared_path
from hift.errors import InputError
from hift.evaluation.conventions import box_iou
from hift.evaluation.results import read_boxes
from hift.tracking import peers

# the ones that need model files are tested on real footage below
MODEL_PEERS = ("nano", "vit")


def real_clip(sequence: str, frames: int = 21):
    """The first ``frames`` frames of a DTB70 mini sequence and their ground-truth boxes."""
    folder = shared_path("data", "benchmarks", "DTB70", sequence)
    images = [cv2.imread(str(path)) for path in sorted((folder / "img").iterdir())[:frames]]
    return images, read_boxes(folder / "groundtruth_rect.txt")[:frames]


def mean_iou(tracker, frames, truth) -> float:
    """Mean IoU with the ground truth over the updates after ``init`` on the first box."""
    tracker.init(frames[0], truth[0])
    boxes = [tracker.update(frame)[0] for frame in frames[1:]]
    return float(np.mean(box_iou(np.array(boxes), truth[1:])))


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


@pytest.mark.parametrize("name", [n for n in peers.PEERS if n not in MODEL_PEERS])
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


def test_nano_follows_a_real_target():
    # measured 0.815 mean IoU over these 20 updates (MountainBike6, DTB70 mini)
    folder = shared_path("peers", "nanotrack_v2")
    frames, truth = real_clip("MountainBike6")
    tracker = peers.create_peer("nano", peers.PeerFiles(nano_backbone=folder / peers.NANO_BACKBONE,
                                                       nano_head=folder / peers.NANO_NECKHEAD))
    assert mean_iou(tracker, frames, truth) > 0.7
    _, score = tracker.update(frames[-1])
    assert 0 <= score <= 1


def test_nano_default_folder_and_env(monkeypatch, tmp_path):
    folder = shared_path("peers", "nanotrack_v2")
    monkeypatch.setenv(peers.NANO_ENV, str(folder))  # conftest points the variable at ../shared
    assert peers.default_nanotrack_dir().name == "nanotrack_v2"
    monkeypatch.delenv(peers.NANO_ENV)  # no variable: no default (the library never looks beside the checkout)
    assert peers.default_nanotrack_dir() is None
    with pytest.raises(InputError, match=f"set \\${peers.NANO_ENV}"):
        peers.create_peer("nano")
    monkeypatch.setenv(peers.NANO_ENV, str(tmp_path))
    with pytest.raises(InputError, match="no ONNX file"):
        peers.create_peer("nano")
    with pytest.raises(InputError, match=f"no ONNX file {tmp_path / 'other' / peers.NANO_BACKBONE}"):
        peers.create_peer("nano", peers.PeerFiles(nano_dir=tmp_path / "other"))


def test_vit_follows_a_real_target_and_reports_its_score(capfd):
    # measured 0.823 mean IoU over these 20 updates (Surfing06), tracking scores 0.4-0.7
    folder = shared_path("peers", "vittrack")
    frames, truth = real_clip("Surfing06")
    tracker = peers.create_peer("vit", peers.PeerFiles(vit_dir=folder))
    assert mean_iou(tracker, frames, truth) > 0.7
    _, score = tracker.update(frames[-1])
    assert 0.2 < score < 1 and score != 1.0  # OpenCV's tracking score, not the found/lost 1/0
    assert "WARN" not in capfd.readouterr().err  # OpenCV's "targets not supported" stays off the terminal


def test_vit_model_file_errors(monkeypatch, tmp_path):
    monkeypatch.setenv(peers.VIT_ENV, str(tmp_path))
    with pytest.raises(InputError, match=f"vit: no ONNX file {tmp_path / peers.VIT_NET}"):
        peers.create_peer("vit")
    (tmp_path / "bad.onnx").write_bytes(b"not a network")
    with pytest.raises(InputError, match="OpenCV cannot load"):
        peers.create_peer("vit", peers.PeerFiles(vit_dir=tmp_path / "bad.onnx")).init(
            np.zeros((64, 64, 3), np.uint8), (10, 10, 20, 20))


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


def _choices(parser, command, option):
    sub = next(a for a in parser._subparsers._group_actions[0].choices.items() if a[0] == command)[1]
    return tuple(next(a for a in sub._actions if option in a.option_strings).choices)


def test_one_tracker_list_for_test_bench_and_the_readme():
    from conftest import REPO
    from hift.cli.main import build_parser

    parser = build_parser()
    assert _choices(parser, "test", "--tracker") == tuple(peers.TRACKERS)
    assert _choices(parser, "bench", "--peer") == peers.PEER_NAMES == tuple(peers.TRACKERS)[1:]
    assert set(peers.PEERS) | {"nano3"} == set(peers.PEER_NAMES)
    readme = (REPO / "README.md").read_text()
    listed = readme[readme.index("# peer trackers:"):].splitlines()[1]
    assert listed.split("(")[0].split() == ["#"] + list(peers.PEER_NAMES)


def test_peer_options_on_test_and_bench(tmp_path, capsys):
    from hift.cli.main import main

    root = shared_path("data", "benchmarks", "DTB70")
    base = ["--dataset", "DTB70", "--root", str(root), "--results", str(tmp_path / "res"), "--sequences", "Gull2"]
    peer = tmp_path / "peer"  # the results go beside the peer folder: nothing is written into an input
    peer.mkdir()
    cases = [
        (["test", *base, "--tracker", "nano3", "--nano3-dir", str(peer)], "no NanoTrack v3 weights file"),
        (["test", *base, "--tracker", "vit", "--vit-dir", str(peer)], "vit: no ONNX file"),
        (["test", *base, "--tracker", "nano", "--nano-dir", str(peer)], "nano: no ONNX file"),
        (["test", *base, "--tracker", "nano", "--nano-head", str(tmp_path / "h.onnx")], "nano: no ONNX file"),
        (["bench", "--peer", "nano3", "--nano3-dir", str(peer)], "no NanoTrack v3 weights file"),
        (["bench", "--peer", "nano", "--nano-dir", str(peer)], "nano: no ONNX file"),
        (["bench", "--peer", "vit", "--vit-dir", str(peer)], "vit: no ONNX file"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("hift: error:")]
        assert len(errors) == 1 and needle in errors[0] and str(tmp_path) in errors[0], (argv, errors)
    assert not (tmp_path / "res").exists()


def test_bench_times_a_peer_from_the_list():
    from hift.deploy.bench import time_peer

    frames, box = moving_square(8)
    assert time_peer(np.stack(frames), box, lambda: peers.create_peer("csrt")) > 0
