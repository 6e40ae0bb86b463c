"""How ``hift track`` and the atomic writer treat outputs: special files written into, old files
never destroyed by a failure, outputs checked before the model loads, and a run that is stopped
(SIGINT, SIGTERM, a bad frame) keeping the boxes and the video of the frames it finished."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from hift.cli.main import main
from hift.io.atomic import write_text_atomic

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def checkpoint(random_checkpoint):
    return random_checkpoint


def _frames(folder, count=4, size=(48, 64)):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    for index in range(count):
        cv2.imwrite(str(folder / f"{index:04d}.png"), rng.integers(0, 255, (*size, 3)).astype(np.uint8))
    return folder


def _video(path, count, fourcc="MJPG", size=(48, 64)):
    rng = np.random.default_rng(2)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, (size[1], size[0]))
    for _ in range(count):
        writer.write(rng.integers(0, 255, (*size, 3)).astype(np.uint8))
    writer.release()
    return path


def _decoded_frames(path):
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    return count


def _track(capsys, *args):
    code = main(["track", *map(str, args), "--device", "cpu", "--quiet"])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def _env():
    return {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}


def _cat(path):
    """A reader of ``path`` (a FIFO) in another process."""
    return subprocess.Popen(["cat", str(path)], stdout=subprocess.PIPE)


# --- the atomic writer --------------------------------------------------------------------------------

@pytest.mark.parametrize("through_link", [False, True])
def test_a_fifo_is_written_into_not_replaced(through_link, tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    target = fifo
    if through_link:  # a link to it is followed
        target = tmp_path / "link.txt"
        target.symlink_to(fifo)
    reader = _cat(fifo)
    try:
        write_text_atomic(target, "1,2,3,4\n")
        out, _ = reader.communicate(timeout=20)
    finally:
        reader.kill()
    assert out == b"1,2,3,4\n"
    assert fifo.is_fifo() and target.is_symlink() == through_link


def test_a_symlink_to_a_regular_file_keeps_the_link(tmp_path):
    real = tmp_path / "real.txt"
    real.write_text("old\n")
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    write_text_atomic(link, "new\n")
    assert link.is_symlink() and real.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.txt", "real.txt"]


def test_dash_is_standard_output(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_text_atomic("-", "a\n")
    assert capsys.readouterr().out == "a\n" and not (tmp_path / "-").exists()


@pytest.fixture
def full_disk(tmp_path):
    """A 64 KiB tmpfs (needs root, as on the test machines); skipped where mounting is refused."""
    mount = tmp_path / "full"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)],
                                           capture_output=True).returncode != 0:
        pytest.skip("needs root to mount a small tmpfs as a full disk")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=False)


def test_a_full_disk_names_the_cause_and_keeps_the_old_file(full_disk):
    from hift.errors import HiftError

    target = full_disk / "boxes.txt"
    target.write_text("precious\n")
    with pytest.raises(HiftError, match="no space left"):
        write_text_atomic(target, "x" * 200_000)
    assert target.read_text() == "precious\n"
    assert [p.name for p in full_disk.iterdir()] == ["boxes.txt"]


# --- hift track: outputs ---------------------------------------------------------------------------------

def test_track_without_out_prints_the_boxes(tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f", count=3)
    code, out, err = _track(capsys, folder, "--init", "10,10,20,16", "--weights", checkpoint)
    assert code == 0, err
    lines = out.splitlines()
    assert len(lines) == 3 and lines[0] == "10.0,10.0,20.0,16.0"
    assert all(len(line.split(",")) == 4 for line in lines)
    assert "3 frames" in err[-1]


def test_track_out_dash_is_standard_output(tmp_path, checkpoint, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    folder = _frames(tmp_path / "f", count=2)
    code, out, err = _track(capsys, folder, "--init", "10,10,20,16", "--weights", checkpoint, "--boxes", "-")
    assert code == 0, err
    assert len(out.splitlines()) == 2 and not (tmp_path / "-").exists()


def test_track_out_to_a_link_to_its_standard_output_reaches_the_reader(tmp_path, checkpoint):
    """What ``--out /dev/stdout`` is (a link to /proc/self/fd/1), as a link of the test's own."""
    folder = _frames(tmp_path / "f", count=2)
    link = tmp_path / "stdout"
    link.symlink_to("/proc/self/fd/1")
    proc = subprocess.run([sys.executable, "-m", "hift", "track", str(folder), "--init", "10,10,20,16",
                           "--weights", str(checkpoint), "--device", "cpu", "--quiet", "--boxes", str(link)],
                          capture_output=True, text=True, timeout=300, env=_env())
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[:2] == ["10.0,10.0,20.0,16.0", proc.stdout.splitlines()[1]]
    assert len([line for line in proc.stdout.splitlines() if line.count(",") == 3]) == 2
    assert link.is_symlink()


def test_unwritable_outputs_are_refused_before_the_model_loads(tmp_path, capsys):
    folder = _frames(tmp_path / "f", count=2)
    missing_weights = tmp_path / "no_such.pt"
    code, _, err = _track(capsys, folder, "--init", "10,10,20,16", "--weights", missing_weights,
                          "--boxes", tmp_path)
    assert code == 2 and "is a folder" in err[-1] and "--boxes" in err[-1], err
    keep = tmp_path / "keep.xyz"
    keep.write_text("precious\n")
    code, _, err = _track(capsys, folder, "--init", "10,10,20,16", "--weights", missing_weights,
                          "--save-video", keep)
    assert code == 2 and "'.xyz'" in err[-1] and str(keep) in err[-1], err
    assert keep.read_text() == "precious\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f", "keep.xyz"]



@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc, where no file can be made")
def test_a_folder_where_no_file_can_be_made_is_refused_before_the_model_loads(tmp_path, capsys):
    # permission bits allow it (root may write anywhere by them); only making a file tells
    folder = _frames(tmp_path / "f", count=2)
    code, _, err = _track(capsys, folder, "--init", "10,10,20,16", "--weights", tmp_path / "no_such.pt",
                          "--boxes", "/proc/boxes.txt")
    assert code == 2 and err == ["hift: error: /proc/boxes.txt: cannot write there "
                                 "(--boxes: No such file or directory)"], err


def test_a_failed_video_leaves_the_old_file_untouched(tmp_path, checkpoint):
    from hift.errors import InputError
    from hift.io.video import AnnotatedVideoWriter

    keep = tmp_path / "keep.xyz"
    keep.write_text("precious\n")
    writer = AnnotatedVideoWriter(keep)
    with pytest.raises(InputError, match="cannot write a '.xyz' video"):
        writer.write(np.zeros((16, 16, 3), np.uint8))
    assert keep.read_text() == "precious\n" and [p.name for p in tmp_path.iterdir()] == ["keep.xyz"]


def test_a_video_on_a_full_disk_says_so(full_disk):
    from hift.errors import HiftError
    from hift.io.video import AnnotatedVideoWriter

    keep = full_disk / "old.mp4"
    keep.write_bytes(b"old video")
    rng = np.random.default_rng(0)
    with pytest.raises(HiftError, match="no space left"):
        with AnnotatedVideoWriter(keep) as writer:
            for _ in range(20):
                writer.write(rng.integers(0, 255, (120, 160, 3)).astype(np.uint8))
    assert keep.read_bytes() == b"old video"
    assert [p.name for p in full_disk.iterdir()] == ["old.mp4"]


# --- hift track: runs that end early ---------------------------------------------------------------------

def _start_track(tmp_path, checkpoint, frames=300):
    folder = _frames(tmp_path / "f", count=frames)
    out, video, log = tmp_path / "out.txt", tmp_path / "v.mp4", tmp_path / "stderr.txt"
    with open(log, "w") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "hift", "track", str(folder), "--init", "10,10,20,16",
                                 "--weights", str(checkpoint), "--device", "cpu", "--boxes", str(out),
                                 "--save-video", str(video)], stdout=subprocess.PIPE, stderr=stderr, env=_env())
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        done = [int(n) for n in re.findall(rf"(\d+)/{frames}", log.read_text())]
        if done and max(done) >= 4:
            return proc, out, video, log
        time.sleep(0.2)
    proc.kill()
    pytest.fail(f"hift track did not get going: {log.read_text()[-500:]}")


@pytest.mark.parametrize("signum,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_stopped_track_keeps_the_boxes_and_the_video_of_the_frames_done(signum, code, tmp_path, checkpoint):
    proc, out, video, log = _start_track(tmp_path, checkpoint)
    proc.send_signal(signum)
    proc.wait(timeout=120)
    lines = log.read_text().splitlines()
    assert proc.returncode == code, lines[-3:]
    match = re.search(r"interrupted by (SIG\w+) after (\d+) frames \(the first frame and (\d+) tracked\)", lines[-1])
    assert match and match.group(1) == signal.Signals(signum).name, lines[-1]
    frames, tracked = int(match.group(2)), int(match.group(3))
    assert 4 <= frames < 300 and tracked == frames - 1
    assert str(out) in lines[-1] and str(video) in lines[-1]
    boxes = out.read_text().splitlines()
    assert len(boxes) == tracked + 1 and boxes[0] == "10.0,10.0,20.0,16.0"
    assert _decoded_frames(video) == frames
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f", "out.txt", "stderr.txt", "v.mp4"]  # no temp left


def test_a_bad_frame_keeps_boxes_and_video_and_names_both(tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f", count=5)
    (folder / "0003.png").write_bytes(b"\x89PNG broken")
    out, video = tmp_path / "o.txt", tmp_path / "v.mp4"
    code, _, err = _track(capsys, folder, "--init", "10,10,20,16", "--weights", checkpoint, "--boxes", out,
                          "--save-video", video)
    assert code == 1
    assert "0003.png" in err[-1] and str(out) in err[-1] and str(video) in err[-1] and "3 frames" in err[-1]
    assert len(out.read_text().splitlines()) == 3 and _decoded_frames(video) == 3


# --- hift track: sources ----------------------------------------------------------------------------------

def test_a_folder_holding_img_is_read_from_img(tmp_path, checkpoint, capsys):
    sequence = tmp_path / "Gull2"
    _frames(sequence / "img", count=3)
    (sequence / "groundtruth_rect.txt").write_text("10,10,20,16\n" * 3)
    code, out, err = _track(capsys, sequence, "--init", "10,10,20,16", "--weights", checkpoint)
    assert code == 0, err
    assert len(out.splitlines()) == 3


@pytest.mark.parametrize("kind", ["video", "image"])
def test_a_one_frame_source_is_a_short_run(kind, tmp_path, checkpoint, capsys):
    if kind == "video":
        source = _video(tmp_path / "one.avi", 1)
    else:
        source = tmp_path / "one.png"
        cv2.imwrite(str(source), np.full((48, 64, 3), 128, np.uint8))
    code, out, err = _track(capsys, source, "--init", "10,10,20,16", "--weights", checkpoint)
    assert code == 0, err
    assert out.splitlines() == ["10.0,10.0,20.0,16.0"]


def test_a_truncated_video_is_tracked_with_a_warning_naming_both_counts(tmp_path, checkpoint, capsys):
    full = _video(tmp_path / "full.avi", 10)
    cut = tmp_path / "cut.avi"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.75)])
    declared = int(cv2.VideoCapture(str(cut)).get(cv2.CAP_PROP_FRAME_COUNT))
    decoded = _decoded_frames(cut)
    assert declared == 10 and 0 < decoded < 10  # what the test relies on: the header survives the cut
    code, out, err = _track(capsys, cut, "--init", "10,10,20,16", "--weights", checkpoint)
    assert code == 0, err
    assert len(out.splitlines()) == decoded
    warnings = [line for line in err if "warning" in line]
    assert len(warnings) == 1 and "10 frames" in warnings[0] and f"only {decoded}" in warnings[0], err


def test_camera_and_stream_sources_are_named_in_the_help(capsys):
    with pytest.raises(SystemExit):
        main(["track", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "camera index" in text and "rtsp://" in text and "http://" in text


def test_a_stream_url_that_does_not_open_is_one_line_exit_2(capsys, checkpoint):
    code, _, err = _track(capsys, "rtsp://127.0.0.1:9/none", "--init", "1,1,4,4", "--weights", checkpoint)
    assert code == 2 and "rtsp://127.0.0.1:9/none" in err[-1] and "stream" in err[-1], err


@pytest.mark.parametrize("args", [["--show", "--init", "10,10,20,16"], []])
def test_windows_on_a_headless_opencv_name_the_gui_extra(args, tmp_path, checkpoint, capsys, monkeypatch):
    from hift.io import display

    monkeypatch.setattr(display, "pygame_installed", lambda: False)  # OpenCV's windows are all there is
    if display.opencv_has_gui():
        pytest.skip("this OpenCV build has a GUI")
    if args and display.window_system() is not None:
        pytest.skip(f"{display.window_system()} draws the --show window here")
    monkeypatch.setenv("DISPLAY", ":0")
    folder = _frames(tmp_path / "f", count=2)
    code, _, err = _track(capsys, folder, "--weights", checkpoint, *args)
    assert code == 2 and "headless" in err[-1] and "hift-tracker[gui]" in err[-1], err
