"""What reaches the user's terminal: a UTF-8 byte order mark in a ground-truth file is read, absurd
result values are one hift warning (not numpy's overflow warnings), OpenCV's own WARN lines stay
out of hift's output."""

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from hift.cli.main import main

REPO = Path(__file__).resolve().parents[1]


def _bench(tmp_path, gt_text, result_text):
    root = tmp_path / "gt"
    (root / "seq0" / "img").mkdir(parents=True)
    for index in range(3):
        cv2.imwrite(str(root / "seq0" / "img" / f"{index:04d}.png"), np.zeros((48, 64, 3), np.uint8))
    (root / "seq0" / "groundtruth.txt").write_bytes(gt_text.encode("utf-8"))
    results = tmp_path / "res"
    (results / "folder" / "x").mkdir(parents=True)
    (results / "folder" / "x" / "seq0.txt").write_text(result_text)
    return root, results


def test_a_byte_order_mark_in_ground_truth_is_read(tmp_path, capsys):
    root, results = _bench(tmp_path, "\ufeff10,10,20,16\n10,10,20,16\n10,10,20,16\n", "10,10,20,16\n" * 3)
    assert main(["eval", "--dataset", "folder", "--root", str(root), "--results", str(results), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "1.000" in out  # the three boxes equal the ground truth


def test_absurd_result_values_are_one_hift_warning(tmp_path):
    root, results = _bench(tmp_path, "10,10,20,16\n" * 3,
                           "10,10,20,16\n1e308,1e308,1e308,1e308\n-1e308,5,1e308,1e308\n")
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    proc = subprocess.run([sys.executable, "-m", "hift", "eval", "--dataset", "folder", "--root", str(root),
                           "--results", str(results), "--quiet"], capture_output=True, text=True, env=env,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hift: warning:") and "2 line(s)" in lines[0], lines


def test_opencv_warn_lines_do_not_reach_the_terminal(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENCV_")}
    env["PYTHONPATH"] = str(REPO / "src")
    proc = subprocess.run([sys.executable, "-m", "hift", "track", "97", "--init", "1,1,5,5"], capture_output=True,
                          text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["hift: error: camera 97: cannot be opened"]
