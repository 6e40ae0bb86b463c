"""The OPE runner: HiFT's first frame, atomic per-sequence files, --resume, the hift tracker branch."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hift.cli.main import main
from hift.errors import InputError
from hift.evaluation.benchmarks import load_benchmark
from hift.evaluation.experiment import axis_aligned_init_box, is_finished, run_benchmark
from hift.evaluation.results import read_boxes


class StubTracker:
    """Moves the box by +1 px in x per frame; records what it was given."""

    name = "stub"

    def __init__(self, fail_at=None):
        self.inits = []
        self.fail_at = fail_at
        self.count = 0

    def init(self, frame, box):
        self.inits.append(tuple(box))
        self.box = list(box)

    def update(self, frame):
        self.count += 1
        if self.fail_at is not None and self.count >= self.fail_at:
            raise RuntimeError("tracker crashed")
        self.box[0] += 1
        return tuple(self.box), 0.9


def make_folder_benchmark(root, gts):
    for name, gt in gts.items():
        (root / name / "img").mkdir(parents=True)
        for i in range(len(gt)):
            cv2.imwrite(str(root / name / "img" / f"{i + 1:04d}.jpg"), np.full((24, 32, 3), 20 * i, np.uint8))
        (root / name / "groundtruth.txt").write_text("".join(",".join(str(v) for v in row) + "\n" for row in gt))


def test_axis_aligned_init_box_follows_hift_test_script():
    assert axis_aligned_init_box([10, 20, 30, 40]) == (10.5, 20.5, 30, 40)
    # an upright rectangle as an 8-value polygon: pysot's area-preserving box gets w, h + 1
    x, y, w, h = axis_aligned_init_box([10, 20, 40, 20, 40, 60, 10, 60])
    assert (w, h) == pytest.approx((31, 41)) and (x + (w - 1) / 2, y + (h - 1) / 2) == pytest.approx((25, 40))
    with pytest.raises(InputError):
        axis_aligned_init_box([1, 2, 3])


def test_run_writes_init_box_first_and_resume(tmp_path):
    gts = {"a": np.array([[4, 5, 10, 8]] * 5, float), "b": np.array([[1, 1, 6, 6]] * 3, float)}
    make_folder_benchmark(tmp_path / "data", gts)
    benchmark = load_benchmark("folder", tmp_path / "data")
    stub = StubTracker()
    summary = run_benchmark(lambda: stub, benchmark, tmp_path / "res", "stub", progress=False)
    assert summary.run == ["a", "b"] and summary.frames == 8 and summary.fps > 0
    boxes = read_boxes(tmp_path / "res" / "folder" / "stub" / "a.txt")
    assert np.allclose(boxes[0], [4.5, 5.5, 10, 8]) and np.allclose(boxes[1:, 0], [5.5, 6.5, 7.5, 8.5])
    assert stub.inits[0] == (4.5, 5.5, 10.0, 8.0)
    # an incomplete result (wrong number of lines) is not finished; a complete one is skipped
    (tmp_path / "res" / "folder" / "stub" / "b.txt").write_text("1,1,6,6\n")
    assert not is_finished(tmp_path / "res" / "folder" / "stub" / "b.txt", 3)
    summary = run_benchmark(lambda: StubTracker(), benchmark, tmp_path / "res", "stub", resume=True, progress=False)
    assert summary.skipped == ["a"] and summary.run == ["b"]
    assert len(read_boxes(tmp_path / "res" / "folder" / "stub" / "b.txt")) == 3


def test_a_crash_leaves_no_partial_result(tmp_path):
    make_folder_benchmark(tmp_path / "data", {"a": np.array([[4, 5, 10, 8]] * 5, float)})
    benchmark = load_benchmark("folder", tmp_path / "data")
    with pytest.raises(RuntimeError):
        run_benchmark(lambda: StubTracker(fail_at=3), benchmark, tmp_path / "res", "stub", progress=False)
    folder = tmp_path / "res" / "folder" / "stub"
    assert not (folder / "a.txt").exists() and not (folder / "a_time.txt").exists()
    assert not folder.exists() or not list(folder.glob(".*.tmp"))


def test_nan_first_ground_truth_is_a_clear_error(tmp_path):
    gt = np.array([[np.nan] * 4, [4, 5, 10, 8]], float)
    make_folder_benchmark(tmp_path / "data", {"a": gt})
    benchmark = load_benchmark("folder", tmp_path / "data")
    with pytest.raises(InputError, match=r"groundtruth.txt:1: the ground truth of frame 1 is NaN"):
        run_benchmark(lambda: StubTracker(), benchmark, tmp_path / "res", "stub", progress=False)


def test_hift_tracker_branch_uses_the_checkpoint_builder(tmp_path, monkeypatch, capsys):
    import hift.factory as factory

    make_folder_benchmark(tmp_path / "data", {"a": np.array([[4, 5, 10, 8]] * 4, float)})
    calls = []

    def fake_builder(weights, backend="fused", device="auto", params=None, threads=None):
        calls.append((weights, device, backend, params))
        return StubTracker()

    monkeypatch.setattr(factory, "build_tracker", fake_builder)
    assert main(["test", "--dataset", "folder", "--root", str(tmp_path / "data"), "--tracker", "hift",
                 "--weights", "model.pth", "--device", "cpu", "--results", str(tmp_path / "res"),
                 "--name", "HiFT-mine", "--quiet", "--param", "lr=0.2", "--backend", "fused"]) == 0
    assert calls == [("model.pth", "cpu", "fused", ["lr=0.2"])]
    assert len(read_boxes(tmp_path / "res" / "folder" / "HiFT-mine" / "a.txt")) == 4
    assert "HiFT-mine on folder: 1 sequences run" in capsys.readouterr().out
