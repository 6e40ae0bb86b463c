"""``hift track`` and ``hift demo`` outputs under failure: a video that cannot be written whole
(a full disk, simulated by cutting the file short) keeps the boxes and the run record and is
reported; Ctrl-C and kill stop ``hift demo`` with what it finished kept; ``--init`` is parsed
strictly, checked before the model loads and clipped in both commands; a refused run leaves no
new folder."""

from __future__ import annotations

import json
import os
import signal

import cv2
import numpy as np
import pytest

import hift.factory as factory
from hift.errors import InputError
from hift.tracking.boxes import parse_box
from test_reliability_eval import cli, one_line_error

FAST = ["--device", "cpu", "--threads", "1", "--quiet", "--backend", "eager"]
INIT = "10,10,20,16"


@pytest.fixture
def frames(tmp_path):
    """A folder of 6 random 64x48 frames."""
    folder = tmp_path / "f"
    folder.mkdir()
    rng = np.random.default_rng(1)
    for index in range(6):
        cv2.imwrite(str(folder / f"{index:04d}.png"), rng.integers(0, 255, (48, 64, 3)).astype(np.uint8))
    return folder


def _decodable_frames(path) -> int:
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.grab():
        count += 1
    capture.release()
    return count


@pytest.fixture
def disk_fills(monkeypatch):
    """Each video OpenCV writes is cut to half its size when released, as a full disk leaves it
    (FFmpeg drops the failed writes; the header, written first or rewritten in place, survives)."""
    import hift.io.video as video

    real = cv2.VideoWriter

    class CutShort:
        def __init__(self, path, *args):
            self.path, self.frames, self.writer = path, 0, real(path, *args)

        def isOpened(self):  # noqa: N802 (OpenCV's name)
            return self.writer.isOpened()

        def write(self, frame):
            self.frames += 1
            self.writer.write(frame)

        def release(self):
            self.writer.release()
            if self.frames > 1 and os.path.exists(self.path):
                os.truncate(self.path, os.path.getsize(self.path) // 2)
                monkeypatch.setattr(video, "_no_space", lambda folder: True)

    monkeypatch.setattr(cv2, "VideoWriter", CutShort)


def _no_temporaries(*folders):
    for folder in folders:
        assert not [p.name for p in folder.iterdir() if p.name.startswith(".")], list(folder.iterdir())


# --- finding 2: the boxes and the run record are kept whatever happens to the video -------------

def test_track_keeps_boxes_and_record_when_the_video_cannot_be_written(frames, tmp_path, random_checkpoint,
                                                                         disk_fills, capsys):
    out, video = tmp_path / "od", tmp_path / "v" / "v.mp4"
    video.parent.mkdir()
    code, stdout, lines = cli(capsys, "track", frames, "--init", INIT, "--weights", random_checkpoint, *FAST,
                              "--out", f"{out}/", "--save-video", video)
    assert code == 1
    one_line_error(lines, video, "no space left on the device", f"the 6 boxes are in {out / 'f.txt'}",
                   f"run record in {out / 'f.run.json'}")
    assert len((out / "f.txt").read_text().splitlines()) == 6
    record = json.loads((out / "f.run.json").read_text())
    assert record["video"] is None and record["frames"] == 6 and record["ended"].startswith("error: ")
    assert not video.exists() and not stdout
    _no_temporaries(video.parent, out)


# --- finding 3: a video cut short (AVI, MKV: their header still counts every frame) is an error --

@pytest.mark.parametrize("suffix", [".avi", ".mkv"])
def test_track_reports_a_video_cut_short(suffix, frames, tmp_path, random_checkpoint, disk_fills, capsys):
    video, boxes = tmp_path / f"v{suffix}", tmp_path / "b.txt"
    code, _, lines = cli(capsys, "track", frames, "--init", INIT, "--weights", random_checkpoint, *FAST,
                         "--boxes", boxes, "--save-video", video)
    assert code == 1
    one_line_error(lines, video, "the video could not be written", f"the 6 boxes are in {boxes}")
    assert not video.exists() and len(boxes.read_text().splitlines()) == 6
    _no_temporaries(tmp_path)


def test_demo_keeps_its_boxes_when_the_video_cannot_be_written(frames, tmp_path, random_checkpoint, disk_fills,
                                                               capsys):
    out = tmp_path / "d"
    code, _, lines = cli(capsys, "demo", "--source", frames, "--init", INIT, "--weights", random_checkpoint, *FAST,
                         "--out", out, "--save-video", tmp_path / "v.mkv")
    assert code == 1
    one_line_error(lines, tmp_path / "v.mkv", "could not be written", f"the 6 boxes are in {out / 'boxes.txt'}")
    assert len((out / "boxes.txt").read_text().splitlines()) == 6 and not (tmp_path / "v.mkv").exists()


# --- finding 4: hift demo stops on SIGINT and SIGTERM as hift track does -------------------------

@pytest.fixture
def sigterm_fails_the_test():
    """Before ``hift demo`` handled SIGTERM, it would have ended pytest: fail the test instead."""
    def handler(signum, frame):
        raise AssertionError("SIGTERM reached the default handler")

    previous = signal.signal(signal.SIGTERM, handler)
    yield
    signal.signal(signal.SIGTERM, previous)


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_demo_interrupted_keeps_the_boxes_and_video_of_the_frames_done(signum, code, frames, tmp_path,
                                                                       random_checkpoint, monkeypatch,
                                                                       sigterm_fails_the_test, capsys):
    import hift.io.overlay as overlay

    real, drawn = overlay.write_overlaid, []

    def write_then_signal(*args, **kwargs):  # the signal arrives while the third frame is drawn
        real(*args, **kwargs)
        drawn.append(1)
        if len(drawn) == 3:
            os.kill(os.getpid(), signum)

    monkeypatch.setattr(overlay, "write_overlaid", write_then_signal)
    out = tmp_path / "d"
    got, _, lines = cli(capsys, "demo", "--source", frames, "--init", INIT, "--weights", random_checkpoint, *FAST,
                        "--out", out)
    assert got == code, lines
    name = signal.Signals(signum).name
    assert lines == [f"hift demo: interrupted by {name} after 3 frames (the first frame and 2 tracked): their 3 "
                     f"boxes are in {out / 'boxes.txt'}; video of those frames in {out / 'tracked.mp4'}"], lines
    assert len((out / "boxes.txt").read_text().splitlines()) == 3
    assert _decodable_frames(out / "tracked.mp4") == 3
    _no_temporaries(out)


# --- finding 10: hift demo --init is clipped to the frame as hift track --init is ----------------

def test_demo_init_is_clipped_like_track(frames, tmp_path, random_checkpoint, capsys):
    out = tmp_path / "d"
    code, _, lines = cli(capsys, "demo", "--source", frames, "--init", "50,40,30,30", "--weights", random_checkpoint,
                         *FAST, "--out", out)
    assert code == 0, lines
    assert "hift demo: warning: --init 50,40,30,30 reaches outside the first frame (64x48 pixels); clipped to "\
           "50,40,14,8" in lines
    assert (out / "boxes.txt").read_text().splitlines()[0] == "50.0,40.0,14.0,8.0"


# --- finding 12: --init refuses an empty field and Python's digit separator ---------------------

@pytest.mark.parametrize("text, needle", [("1,,2,3,4", "got 5 (an empty field)"), ("1,2,3,4,", "an empty field"),
                                          ("1_0,2,30,4", "'1_0'")])
def test_init_with_an_empty_field_or_a_digit_separator_is_refused(text, needle, frames, capsys):
    with pytest.raises(InputError) as error:
        parse_box(text)
    assert needle in str(error.value) and "\n" not in str(error.value)
    code, _, lines = cli(capsys, "track", frames, "--init", text, "--quiet")
    assert code == 2
    one_line_error(lines, "--init", needle)
    assert parse_box("1, 2, 3, 4") == parse_box(" 1 2 3 4\n") == (1.0, 2.0, 3.0, 4.0)


# --- finding 13: checked before the model loads; no folder left; a sliver inside is clipped -----

@pytest.mark.parametrize("command", ["track", "demo"])
def test_a_box_outside_the_frame_is_refused_before_the_model_loads_leaving_no_folder(command, frames, tmp_path,
                                                                                     monkeypatch, capsys):
    monkeypatch.setattr(factory, "build_tracker", lambda *a, **k: pytest.fail("the model was loaded"))
    out = tmp_path / "new" / "out"
    source = [frames] if command == "track" else ["--source", frames]
    code, _, lines = cli(capsys, command, *source, "--init", "-10,-10,5,5", "--out", f"{out}/", "--quiet")
    assert code == 2
    one_line_error(lines, "lies entirely outside the 64x48 frame")
    assert lines[0].startswith("hift: error:") and not (tmp_path / "new").exists()


def test_a_refused_demo_leaves_no_new_output_folder(frames, tmp_path, capsys):
    out = tmp_path / "dvid"
    code, _, lines = cli(capsys, "demo", "--source", frames, "--init", INIT, "--out", out,
                         "--save-video", tmp_path / "v.xyz", "--quiet")
    assert code == 2
    one_line_error(lines, "v.xyz", "cannot write a video there")
    assert not out.exists()


def test_a_box_less_than_a_pixel_inside_is_clipped_to_the_nearest_pixel(frames, tmp_path, random_checkpoint,
                                                                        capsys):
    boxes = tmp_path / "b.txt"
    code, _, lines = cli(capsys, "track", frames, "--init", "63.5,2,30,4", "--weights", random_checkpoint, *FAST,
                         "--boxes", boxes)
    assert code == 0, lines
    assert ("hift track: warning: --init 63.5,2,30,4 has less than a pixel inside the first frame (64x48 pixels); "
            "clipped to 63,2,1,4") in lines
    assert boxes.read_text().splitlines()[0] == "63.0,2.0,1.0,4.0"
    from hift.io.guard import fit_init_box

    assert fit_init_box((-29.5, 2, 30, 4), (48, 64))[0] == (0.0, 2.0, 1.0, 4.0)
    assert fit_init_box((50, 40, 30, 30), (48, 64))[0] == (50.0, 40.0, 14.0, 8.0)
