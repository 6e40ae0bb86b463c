"""Reliability of ``hift train``: kill -9 mid-run then --resume loses at most one checkpoint
interval; a corrupt image in a training source is skipped, counted in the log, and training goes on."""

import csv
import json
import os
import signal
import subprocess
import sys
import cv2
import numpy as np
from conftest import HeldRun

SMOKE = ["--config", "cpu_smoke", "--threads", "1", "--no-progress", "--set", "batch_size=2",
         "--set", "data.samples_per_epoch=40", "--set", "validation.enabled=false", "--set", "epochs=1"]


def _train(out, *extra):
    return [sys.executable, "-m", "hift", "train", "--out", str(out), *SMOKE, *extra]


def _steps(out):
    with open(out / "train_log.csv") as f:
        return [int(row["step"]) for row in csv.DictReader(f)]


def test_kill_9_then_resume_loses_at_most_one_checkpoint_interval(tmp_path):
    out = tmp_path / "run"
    latest = out / "checkpoints" / "latest.pt"
    # held after the third checkpoint (every step in cpu_smoke, after the step's log row): the kill
    # lands mid-run at a known step however fast or slow the machine is
    held = HeldRun(tmp_path / "barrier", ["train", "--out", out, *SMOKE], after_replace="latest.pt", count=3,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    held.wait_held()
    proc = held.process
    assert proc.poll() is None, "training ended before it could be killed"
    assert latest.is_file() and len(_steps(out)) >= 3
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    logged_before_kill = max(_steps(out))
    import torch

    assert torch.load(latest, weights_only=True)["step"] >= 1  # the last complete checkpoint reads back

    resumed = subprocess.run(_train(out, "--resume"), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    summary = resumed.stdout.strip().splitlines()[-1]
    assert "hift train: 20 steps" in summary, summary
    this_run = int(summary.split("(")[1].split(" this run")[0])
    # checkpoints every step in cpu_smoke: at most the step in flight is redone
    assert 20 - this_run >= logged_before_kill - 1


def test_corrupt_training_image_is_skipped_and_counted(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    rng = np.random.default_rng(0)
    entries = []
    for index in range(6):
        name = f"{index}.jpg"
        image = rng.integers(0, 255, (160, 200, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / name), image)
        entries.append({"file": name, "width": 200, "height": 160, "boxes": [[60, 50, 60, 50]], "labels": ["x"]})
    (folder / "0.jpg").write_bytes(b"not a jpeg")
    (folder / "annotations.json").write_text(json.dumps(entries))
    out = tmp_path / "run"
    args = _train(out, "--set", "max_steps=6", "--set", "data.sources.0.kind=image_boxes",
                  "--set", f"data.sources.0.annotation={folder / 'annotations.json'}",
                  "--set", "data.sources.0.frame_range=1", "--set", "data.negative=0.0")
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = proc.stdout.strip().splitlines()[-1]
    assert "hift train: 6 steps" in summary
    with open(out / "train_log.csv") as f:
        skipped = sum(int(row["skipped_images"]) for row in csv.DictReader(f))
    assert skipped >= 1 and "unreadable images skipped" in summary
    assert " 0 unreadable images skipped" not in summary
