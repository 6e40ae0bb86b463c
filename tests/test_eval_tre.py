"""Temporal robustness evaluation (OTB's TRE): start frames, the derived benchmark, and
`hift test/eval --segments` end to end on a generated folder sequence (no ../shared needed)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from hift.cli.main import main
from hift.errors import InputError
from hift.evaluation.benchmarks import Benchmark, Sequence, load_benchmark, segment_starts, temporal_segments
from hift.evaluation.experiment import axis_aligned_init_box
from hift.evaluation.results import read_boxes


def _boxes(n):
    return np.array([[10.0 + 2 * k, 12.0 + k, 20.0, 16.0] for k in range(n)])


def test_starts_are_evenly_spaced_and_skip_frames_without_a_box():
    gt = _boxes(12)
    assert segment_starts(gt, 3) == [0, 4, 8]
    gt[4:6] = np.nan          # no box: the run starts at the next annotated frame
    gt[8, 2] = 0.0            # an empty box is not a valid start either
    assert segment_starts(gt, 3) == [0, 6, 9]
    gt[6:] = np.nan           # nothing left to start from: later runs are dropped, not duplicated
    assert segment_starts(gt, 3) == [0]
    assert segment_starts(_boxes(2), 5) == [0, 1]


def test_segments_slice_frames_boxes_and_flags_and_keep_the_conventions():
    gt = _boxes(10)
    frames = [f"f{k}.jpg" for k in range(10)]
    absent = np.zeros(10, bool)
    absent[7] = True
    source = Benchmark("UAV123", None, [Sequence("car", frames, gt, ("SV",), absent)], complete=False)
    tre = temporal_segments(source, 2)
    assert tre.name == "UAV123_TRE2" and tre.dataset == "UAV123" and not tre.complete
    assert tre.names == ["car_from0001", "car_from0006"]
    second = tre["car_from0006"]
    assert second.frame_paths == frames[5:] and np.array_equal(second.ground_truth, gt[5:])
    assert second.absent.tolist() == absent[5:].tolist() and second.attributes == ("SV",)
    with pytest.raises(InputError, match="at least 2 runs"):
        temporal_segments(source, 1)


@pytest.fixture
def folder_sequence(tmp_path):
    """A 12-frame clip of a textured square moving right and down (64 x 96 frames)."""
    root = tmp_path / "clips"
    img = root / "square" / "img"
    img.mkdir(parents=True)
    rng = np.random.default_rng(0)
    background = rng.integers(0, 60, (64, 96, 3), dtype=np.uint8)
    patch = rng.integers(120, 255, (16, 20, 3), dtype=np.uint8)
    gt = _boxes(12)
    gt[:, 0] = 8 + 3 * np.arange(12)
    gt[:, 1] = 10 + 2 * np.arange(12)
    for k, (x, y, w, h) in enumerate(gt.astype(int)):
        frame = background.copy()
        frame[y:y + h, x:x + w] = patch
        cv2.imwrite(str(img / f"{k + 1:06d}.jpg"), frame)
    np.savetxt(root / "square" / "groundtruth.txt", gt, fmt="%.1f", delimiter=",")
    return root, gt


def test_test_and_eval_with_segments(folder_sequence, tmp_path, capsys):
    root, gt = folder_sequence
    results = tmp_path / "results"
    assert main(["test", "--dataset", "folder", "--root", str(root), "--tracker", "csrt", "--segments", "3",
                 "--results", str(results), "--quiet", "--threads", "1"]) == 0
    folder = results / "folder_TRE3" / "csrt"
    for start in (0, 4, 8):
        boxes = read_boxes(folder / f"square_from{start + 1:04d}.txt")
        assert len(boxes) == 12 - start
        # each run starts like a one-pass run, from the ground truth of its own first frame
        assert np.allclose(boxes[0], axis_aligned_init_box(gt[start]), atol=1e-3)
    assert not (results / "folder").exists()  # one-pass results are kept apart

    # results equal to the ground truth score as a perfect run; eval finds the runs by the same names
    perfect = results / "folder_TRE3" / "truth"
    perfect.mkdir()
    for start in (0, 4, 8):
        np.savetxt(perfect / f"square_from{start + 1:04d}.txt", gt[start:], fmt="%.3f", delimiter=",")
    capsys.readouterr()
    out_json = tmp_path / "tre.json"
    assert main(["eval", "--dataset", "folder", "--root", str(root), "--segments", "3",
                 "--results", str(results), "--json", str(out_json)]) == 0
    scores = json.loads(out_json.read_text())
    report = scores["reports"][0] if "reports" in scores else scores
    assert report["trackers"]["truth"]["sequences"] == 3
    # hift convention: 21 thresholds 0, 0.05 .. 1 and IoU > threshold, so a perfect run scores 20/21
    assert report["trackers"]["truth"]["success_auc"] == pytest.approx(20 / 21)
    assert report["trackers"]["truth"]["success_auc"] >= report["trackers"]["csrt"]["success_auc"]
    assert "folder_TRE3" in capsys.readouterr().out

    # the one-pass benchmark and the TRE one are not interchangeable
    one_pass = load_benchmark("folder", root)
    assert one_pass.names == ["square"]
    capsys.readouterr()
    assert main(["eval", "--dataset", "folder", "--root", str(root), "--segments", "4",
                 "--results", str(results)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "folder_TRE4" in err[0]
