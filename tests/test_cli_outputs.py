"""``hift track``'s outputs in the one vocabulary: ``--out DIR`` is the output folder (the boxes
``NAME.txt`` and the run record ``NAME.run.json``), ``--boxes FILE`` the box file, standard
output without either; ``--out FILE`` is the old spelling of ``--boxes`` with one warning line."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pytest

from hift.cli.common import output_stem
from hift.cli.main import main

INIT = "10,10,20,16"


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    """A sequence folder ``seq/img`` of four 48x64 frames."""
    img = tmp_path_factory.mktemp("data") / "seq" / "img"
    img.mkdir(parents=True)
    rng = np.random.default_rng(1)
    for index in range(4):
        cv2.imwrite(str(img / f"{index:04d}.png"), rng.integers(0, 255, (48, 64, 3)).astype(np.uint8))
    return img


def _track(capsys, source, checkpoint, *extra):
    code = main(["track", str(source), "--init", INIT, "--weights", str(checkpoint), "--device", "cpu",
                 "--backend", "eager", "--quiet", *map(str, extra)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def test_output_stems_name_the_source():
    assert output_stem("/data/DTB70/Gull2/img") == "Gull2" == output_stem("/data/DTB70/Gull2/img/")
    assert output_stem("/videos/flight 3.mp4") == "flight 3"
    assert output_stem("0") == "camera0" and output_stem("12") == "camera12"
    assert output_stem("rtsp://10.0.0.2:554/live/cam1.sdp?token=x") == "cam1"
    assert output_stem("http://drone.local:8080/") == "drone.local_8080"


def test_out_folder_holds_the_boxes_and_the_run_record(seq, random_checkpoint, tmp_path, capsys):
    code, stdout_boxes, err = _track(capsys, seq, random_checkpoint, "--param", "window_influence=0.3")
    assert code == 0, err
    assert len(stdout_boxes.splitlines()) == 4 and stdout_boxes.splitlines()[0] == "10.0,10.0,20.0,16.0"
    out = tmp_path / "out"
    out.mkdir()
    video = out / "seq.mp4"
    code, summary, err = _track(capsys, seq, random_checkpoint, "--param", "window_influence=0.3", "--out", out,
                                "--save-video", video)
    assert code == 0, err
    assert not [line for line in err if "deprecated" in line], err
    assert sorted(p.name for p in out.iterdir()) == ["seq.mp4", "seq.run.json", "seq.txt"]
    assert (out / "seq.txt").read_text() == stdout_boxes  # the same boxes as on standard output
    assert f"boxes in {out / 'seq.txt'}" in summary and f"run record in {out / 'seq.run.json'}" in summary
    record = json.loads((out / "seq.run.json").read_text())
    assert record["source"] == str(seq) and record["init_box"] == [10.0, 10.0, 20.0, 16.0]
    assert record["frames"] == 4 and record["ended"] == "finished" and record["fps"] > 0
    assert record["boxes"] == str(out / "seq.txt") and record["video"] == str(video)
    tracker = record["tracker"]
    assert tracker["param"] == {"window_influence": "0.3"} and tracker["backend"] == tracker["runs_as"] == "eager"
    assert tracker["weights_sha256"] == hashlib.sha256(random_checkpoint.read_bytes()).hexdigest()


def test_a_new_folder_is_written_with_a_trailing_slash_and_boxes_may_go_elsewhere(seq, random_checkpoint, tmp_path,
                                                                                   capsys):
    out = tmp_path / "new"
    code, stdout_boxes, err = _track(capsys, seq, random_checkpoint, "--out", f"{out}/", "--boxes", "-")
    assert code == 0, err
    assert len(stdout_boxes.splitlines()) == 4 and not [line for line in err if "deprecated" in line]
    assert sorted(p.name for p in out.iterdir()) == ["seq.run.json"]
    assert json.loads((out / "seq.run.json").read_text())["boxes"] == "standard output"
    boxes = tmp_path / "b.txt"
    code, _, err = _track(capsys, seq, random_checkpoint, "--out", out, "--boxes", boxes)
    assert code == 0, err
    assert boxes.read_text() == stdout_boxes and sorted(p.name for p in out.iterdir()) == ["seq.run.json"]


def test_out_file_is_the_old_spelling_of_boxes_with_one_warning(seq, random_checkpoint, tmp_path, capsys):
    code, stdout_boxes, _ = _track(capsys, seq, random_checkpoint)
    old = tmp_path / "old.txt"
    code, _, err = _track(capsys, seq, random_checkpoint, "--out", old)
    assert code == 0, err
    warnings = [line for line in err if line.startswith("hift: deprecated:")]
    assert len(warnings) == 1 and "--boxes" in warnings[0] and str(old) in warnings[0], err
    assert old.read_text() == stdout_boxes and sorted(p.name for p in tmp_path.iterdir()) == ["old.txt"]
    code, _, err = _track(capsys, seq, random_checkpoint, "--out", tmp_path / "a.txt", "--boxes", tmp_path / "b.txt")
    errors = [line for line in err if line.startswith("hift: error:")]
    assert code == 2 and len(errors) == 1 and "--boxes only" in errors[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.txt"]


def test_the_record_says_how_a_failed_run_ended_and_the_guard_covers_the_folder(seq, random_checkpoint, tmp_path,
                                                                                capsys):
    frames = tmp_path / "broken"
    frames.mkdir()
    for frame in sorted(seq.iterdir()):
        (frames / frame.name).write_bytes(frame.read_bytes())
    (frames / "0002.png").write_bytes(b"\x89PNG broken")
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = _track(capsys, frames, random_checkpoint, "--out", out)
    assert code == 1 and "0002.png" in err[-1], err
    record = json.loads((out / "broken.run.json").read_text())
    assert record["frames"] == 2 and record["ended"].startswith("error: ") and "0002.png" in record["ended"]
    assert len((out / "broken.txt").read_text().splitlines()) == 2
    # the source's own folder as --out: refused before anything is written there
    before = sorted(p.name for p in seq.iterdir())
    code, _, err = _track(capsys, seq, random_checkpoint, "--out", seq)
    errors = [line for line in err if line.startswith("hift: error:")]
    assert code == 2 and len(errors) == 1 and "--out" in errors[0] and "input SOURCE" in errors[0], err
    assert sorted(p.name for p in seq.iterdir()) == before
