"""Outputs a person can read: `hift demo --source /abs/path/Gull2/img` names its plots after the
sequence, and the saved video carries the frame number, the score and a legend."""

from __future__ import annotations

import shutil

import numpy as np

from conftest import shared_path
from hift.cli.demo_cmd import short_name
from hift.cli.main import main
from test_eval_overlay import video_frames


def test_short_names():
    assert short_name("/data/DTB70/Gull2/img") == "Gull2"
    assert short_name("/data/DTB70/Gull2/img/") == "Gull2"
    assert short_name("/data/DTB70/Gull2") == "Gull2"
    assert short_name("/videos/flight 3.mp4") == "flight 3"


def test_demo_on_an_absolute_frame_folder(tmp_path, capsys):
    import cv2

    source = shared_path("data", "benchmarks", "DTB70", "Gull2")
    clip = tmp_path / "deep" / "down" / "Gull2"
    (clip / "img").mkdir(parents=True)
    images = sorted((source / "img").iterdir())[:6]
    for image in images:
        shutil.copy(image, clip / "img" / image.name)
    lines = (source / "groundtruth_rect.txt").read_text().splitlines()[:6]
    (clip / "groundtruth_rect.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert main(["demo", "--source", str((clip / "img").resolve()), "--out", str(out), "--threads", "1"]) == 0
    plots = sorted(p.name for p in out.iterdir() if p.suffix in (".png", ".pdf"))
    assert plots == ["Gull2_precision.pdf", "Gull2_precision.png", "Gull2_success.pdf", "Gull2_success.png"]
    frames = video_frames(out / "tracked.mp4")
    assert len(frames) == 6
    original = cv2.imread(str(images[2])).astype(int)
    corner = np.s_[:70, :260]  # frame number, score and legend lie at the top left
    assert np.abs(frames[2][corner] - original[corner]).mean() > 10
    assert np.abs(frames[2][-100:, -300:] - original[-100:, -300:]).mean() < 4  # the rest: the frame itself
