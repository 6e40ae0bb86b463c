"""A full disk: the failing write names its file and the cause, exit 1, and leaves no half-written
file, no orphan time file, and no log row of a step whose checkpoint was not saved (issue 29, defect 8)."""

from __future__ import annotations

import csv
import os

import torch

from hift.errors import HiftError
from hift.io.logs import truncate_rows_after
from test_reliability_eval import cli, make_benchmark

SMOKE = ["--config", "cpu_smoke", "--threads", "1", "--no-progress", "--set", "batch_size=2",
         "--set", "data.samples_per_epoch=20", "--set", "validation.enabled=false", "--set", "epochs=1"]


class _NoSpace:
    total, used, free = 1 << 20, 1 << 20, 0


def _full_disk_after(monkeypatch, saves_that_succeed):
    """torch.save succeeds ``saves_that_succeed`` times, then fails as PyTorch's writer does on a full disk."""
    real_save, calls = torch.save, []

    def save(obj, target, *args, **kwargs):
        calls.append(target)
        if len(calls) <= saves_that_succeed:
            return real_save(obj, target, *args, **kwargs)
        with open(target, "wb") as stream:
            stream.write(b"PK\x03\x04 half a checkpoint")
        monkeypatch.setattr("shutil.disk_usage", lambda folder: _NoSpace())
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 128 vs 0")

    monkeypatch.setattr(torch, "save", save)


def test_train_on_a_full_disk_logs_no_step_whose_checkpoint_is_missing(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    _full_disk_after(monkeypatch, 3)  # checkpoints of steps 1-3 are written; that of step 4 is not
    code, _, lines = cli(capsys, "train", "--out", out, *SMOKE)
    latest = out / "checkpoints" / "latest.pt"
    errors = [line for line in lines if line.startswith("hift: error:")]
    assert code == 1 and len(errors) == 1, lines
    assert errors[0] == f"hift: error: {latest}: cannot write the checkpoint (no space left on the device)"
    saved = torch.load(latest, weights_only=True)["step"]
    with open(out / "train_log.csv") as stream:
        logged = [int(row["step"]) for row in csv.DictReader(stream)]
    assert saved == 3 and max(logged) == saved, logged
    assert [p.name for p in latest.parent.iterdir()] == ["latest.pt"]  # no temporary file left


def test_hift_test_on_a_full_disk_names_the_result_file_and_leaves_no_orphan_time_file(tmp_path, monkeypatch,
                                                                                         capsys):
    root = tmp_path / "bench"
    make_benchmark(root, n_sequences=3, n_frames=6)
    from hift.evaluation import experiment

    real, written = experiment.write_boxes, []

    def write_boxes(path, boxes):
        if len(written) == 1:  # the second result file does not fit
            raise HiftError(f"{path}: cannot write (no space left on the device)")
        written.append(path)
        return real(path, boxes)

    monkeypatch.setattr(experiment, "write_boxes", write_boxes)
    results = tmp_path / "res"
    code, _, lines = cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf", "--results",
                         results, "--quiet")
    folder = results / "folder" / "kcf"
    assert code == 1 and len(lines) == 1, lines
    assert str(folder / "seq1.txt") in lines[0] and "no space left on the device" in lines[0]
    assert ".hift_run.json" not in lines[0]
    names = sorted(p.name for p in folder.iterdir())
    assert names == [".hift_run.json", "seq0.txt", "seq0_time.txt"], names  # no seq1_time.txt without seq1.txt


def test_truncating_a_log_keeps_the_rows_up_to_the_step_byte_for_byte(tmp_path):
    log = tmp_path / "train_log.csv"
    log.write_text("step,loss\n1,0.5\n2,0.4\n3,0.3\n4,0.")
    assert truncate_rows_after(log, 2) == 2
    assert log.read_text() == "step,loss\n1,0.5\n2,0.4\n"
    assert truncate_rows_after(log, 9) == 0 and truncate_rows_after(tmp_path / "none.csv", 1) == 0
    assert os.path.getsize(log) == len("step,loss\n1,0.5\n2,0.4\n")
