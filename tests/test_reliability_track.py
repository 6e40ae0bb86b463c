"""Bad input to ``hift track`` and the tracker: one-line errors with exit code 2, or tracked
without a crash, as issue "Reliability" lists; plus a hypothesis fuzz of ``update``."""

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hift.cli.main import main
from hift.tracking.backend import Prediction, TrackerBackend
from hift.tracking.tracker import HiFTTracker


@pytest.fixture(scope="module")
def checkpoint(random_checkpoint):
    return random_checkpoint


def _frames(folder, count=4, size=(48, 64), channels=3, dtype=np.uint8, start=0):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    top = 65535 if dtype == np.uint16 else 255
    for index in range(start, start + count):
        shape = size if channels == 1 else (*size, channels)
        cv2.imwrite(str(folder / f"{index:04d}.png"), rng.integers(0, top, shape).astype(dtype))
    return folder


def _track(capsys, *args):
    code = main(["track", *map(str, args), "--device", "cpu"])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def _one_line_error(lines, *needles):
    errors = [line for line in lines if line.startswith("hift: error:")]
    assert len(errors) == 1, lines
    for needle in needles:
        assert needle in errors[0], errors[0]


@pytest.mark.parametrize("make", ["missing", "empty", "not_video"])
def test_bad_sources_exit_2_naming_the_path(make, tmp_path, checkpoint, capsys):
    path = tmp_path / make
    if make == "empty":
        path.mkdir()
    elif make == "not_video":
        path = tmp_path / "clip.mp4"
        path.write_bytes(b"this is not a video")
    code, _, lines = _track(capsys, path, "--init", "1,1,8,8", "--weights", checkpoint)
    assert code == 2
    _one_line_error(lines, str(path))


def test_undecodable_middle_frame_stops_naming_it_and_keeps_results(tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f", count=5)
    bad = folder / "0002.png"
    bad.write_bytes(b"\x89PNG broken")
    out = tmp_path / "out.txt"
    code, _, lines = _track(capsys, folder, "--init", "10,10,20,16", "--weights", checkpoint, "--boxes", out)
    assert code == 1
    _one_line_error(lines, str(bad))
    assert len(out.read_text().splitlines()) == 2  # frames 0 and 1 were tracked and kept

    code, stdout, _ = _track(capsys, folder, "--init", "10,10,20,16", "--weights", checkpoint, "--boxes", out,
                             "--skip-bad-frames")
    assert code == 0
    assert "1 bad frames skipped" in stdout
    lines = out.read_text().splitlines()
    assert len(lines) == 5 and lines[2] == lines[1]


def test_frame_of_another_size_is_an_error_naming_it(tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f", count=3)
    _frames(folder, count=1, size=(40, 64), start=3)
    code, _, lines = _track(capsys, folder, "--init", "10,10,20,16", "--weights", checkpoint)
    assert code == 1
    _one_line_error(lines, "0003.png", "64x40")


@pytest.mark.parametrize("channels,dtype", [(1, np.uint8), (4, np.uint8), (3, np.uint16), (1, np.uint16)])
def test_gray_rgba_and_16_bit_frames_are_accepted(channels, dtype, tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f", count=2, channels=channels, dtype=dtype)
    code, _, _ = _track(capsys, folder, "--init", "10,10,20,16", "--weights", checkpoint)
    assert code == 0


@pytest.mark.parametrize("box", ["-10,-10,30,30", "50,40,40,40", "-5,5,200,200", "0,0,64,48"])
def test_partly_outside_or_larger_boxes_are_tracked(box, tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f", count=3)
    out = tmp_path / "o.txt"
    code, _, lines = _track(capsys, folder, "--init", box, "--weights", checkpoint, "--boxes", out)
    assert code == 0, lines
    assert len(out.read_text().splitlines()) == 3


@pytest.mark.parametrize("box,needle", [
    ("100,100,10,10", "entirely outside"), ("1,1,0,5", "positive"), ("1,1,-3,5", "positive"),
    ("1,1,nan,5", "non-finite"), ("1,2,3", "expected 4"), ("1,2,3,4,5", "expected 4"), ("a,b,c,d", "not four numbers"),
])
def test_bad_init_boxes_exit_2(box, needle, tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f", count=2)
    code, _, lines = _track(capsys, folder, "--init", box, "--weights", checkpoint)
    assert code == 2
    _one_line_error(lines, needle)


def test_tiny_frames_are_tracked(tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f", count=3, size=(8, 12))
    code, _, lines = _track(capsys, folder, "--init", "2,2,4,4", "--weights", checkpoint)
    assert code == 0, lines


@pytest.mark.parametrize("kind", ["missing", "truncated", "not_checkpoint", "wrong_architecture", "pickle_of_list"])
def test_bad_checkpoints_exit_2_with_one_line_reason(kind, tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f", count=2)
    path = tmp_path / f"{kind}.pt"
    if kind == "truncated":
        path.write_bytes(checkpoint.read_bytes()[:5000])
    elif kind == "not_checkpoint":
        path.write_text("hello")
    elif kind == "wrong_architecture":
        data = torch.load(checkpoint, weights_only=True)
        data["architecture"] = "siamrpn"
        torch.save(data, path)
    elif kind == "pickle_of_list":
        torch.save([1, 2, 3], path)
    code, _, lines = _track(capsys, folder, "--init", "10,10,20,16", "--weights", path)
    assert code == 2
    _one_line_error(lines, str(path))


def test_debug_shows_the_traceback(tmp_path, checkpoint):
    from hift.errors import InputError

    with pytest.raises(InputError):
        main(["track", str(tmp_path / "nope"), "--init", "1,1,4,4", "--weights", str(checkpoint), "--debug"])


class RandomOutputBackend(TrackerBackend):
    """Arbitrary network outputs (extreme logits, loc beyond +-1): fuzzes the tracker's crop and
    post-processing far beyond what a trained network produces; the real network runs below."""

    name = "random"

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)

    def template(self, patch):
        assert patch.shape == (127, 127, 3) and patch.dtype == np.uint8
        return []

    def set_template(self, features):
        pass

    def predict(self, patch, with_features=False):
        assert patch.shape == (287, 287, 3) and patch.dtype == np.uint8
        scale = self.rng.choice([0.1, 1.0, 30.0])
        return Prediction(*((self.rng.standard_normal(shape) * scale).astype(np.float32)
                            for shape in ((2, 11, 11), (1, 11, 11), (4, 11, 11))))


def _check_updates(tracker, rng, height, width, box, updates=3):
    tracker.init(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), box)
    for _ in range(updates):
        (x, y, w, h), score = tracker.update(rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
        assert all(math.isfinite(v) for v in (x, y, w, h, score))
        cx, cy = x + w / 2, y + h / 2
        assert 0 <= cx <= width and 0 <= cy <= height
        assert min(10, width) <= w <= max(10, width) and min(10, height) <= h <= max(10, height)


FRAME_SIDE = st.integers(1, 120)
BOXES = st.tuples(st.floats(-50, 150), st.floats(-50, 150), st.floats(0.5, 1e5), st.floats(0.5, 1e5))


@settings(max_examples=60, deadline=None)
@given(height=FRAME_SIDE, width=FRAME_SIDE, box=BOXES, seed=st.integers(0, 2**16))
def test_update_never_raises_and_stays_in_bounds(height, width, box, seed):
    tracker = HiFTTracker(backend=RandomOutputBackend(seed))
    _check_updates(tracker, np.random.default_rng(seed), height, width, box)


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(height=FRAME_SIDE, width=FRAME_SIDE, box=BOXES, seed=st.integers(0, 2**16))
def test_update_with_the_network_stays_in_bounds(random_model, height, width, box, seed):
    _check_updates(HiFTTracker(random_model, device="cpu"), np.random.default_rng(seed), height, width, box, updates=2)
