"""`hift test` on the shared DTB70 frames with CSRT, `--resume`, and `hift eval` reports and plots."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from conftest import shared_path
from hift.cli.main import main
from hift.evaluation.benchmarks import load_benchmark
from hift.evaluation.experiment import axis_aligned_init_box
from hift.evaluation.results import read_boxes

SEQUENCES = ("Gull2", "MountainBike6", "Surfing06")


@pytest.fixture(scope="module")
def csrt_run(tmp_path_factory):
    """One CSRT run over the three shared DTB70 sequences (424 frames, about 15 s on one core)."""
    root = shared_path("data", "benchmarks", "DTB70")
    results = tmp_path_factory.mktemp("results")
    start = time.perf_counter()
    code = main(["test", "--dataset", "DTB70", "--root", str(root), "--tracker", "csrt",
                 "--results", str(results), "--sequences", ",".join(SEQUENCES), "--quiet", "--threads", "1"])
    assert code == 0
    return root, results, time.perf_counter() - start


def test_csrt_results_match_ground_truth_lengths(csrt_run):
    root, results, seconds = csrt_run
    benchmark = load_benchmark("DTB70", root, sequences=",".join(SEQUENCES))
    for sequence in benchmark:
        boxes = read_boxes(results / "DTB70" / "csrt" / f"{sequence.name}.txt")
        times = (results / "DTB70" / "csrt" / f"{sequence.name}_time.txt").read_text().split()
        assert len(boxes) == len(sequence) == len(times)
        # the first line is HiFT's init box (ground truth through get_axis_aligned_bbox)
        assert np.allclose(boxes[0], axis_aligned_init_box(sequence.ground_truth[0]), atol=1e-4)
        assert np.allclose(boxes[0], sequence.ground_truth[0] + [0.5, 0.5, 0, 0], atol=1e-4)
        assert np.isfinite(boxes).all()
    assert seconds < 90


def test_resume_skips_finished_sequences(csrt_run, capsys):
    root, results, _ = csrt_run
    folder = results / "DTB70" / "csrt"
    before = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.txt")}
    (folder / "MountainBike6.txt").unlink()       # an unfinished sequence: its result is missing
    capsys.readouterr()
    assert main(["test", "--dataset", "DTB70", "--root", str(root), "--tracker", "csrt", "--results", str(results),
                 "--sequences", ",".join(SEQUENCES), "--resume", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "1 sequences run, 2 skipped" in out
    after = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.txt")}
    assert after["Gull2.txt"] == before["Gull2.txt"] and after["Surfing06.txt"] == before["Surfing06.txt"]
    assert (folder / "MountainBike6.txt").is_file() and after["MountainBike6_time.txt"] != before["MountainBike6_time.txt"]


def test_eval_reports_json_and_plots(csrt_run, tmp_path, capsys):
    root, results, _ = csrt_run
    capsys.readouterr()
    json_path, plots = tmp_path / "r.json", tmp_path / "plots"
    assert main(["eval", "--dataset", "DTB70", "--root", str(root), "--results", str(results),
                 "--json", str(json_path), "--plots", str(plots), "--markdown", str(tmp_path / "r.md"),
                 "--latex", str(tmp_path / "r.tex"), "--convention", "pysot", "--sequences", ",".join(SEQUENCES)]) == 0
    out = capsys.readouterr().out
    assert "convention: pysot" in out and "csrt" in out
    data = json.loads(json_path.read_text())
    assert data["dataset"] == "DTB70" and data["convention"] == "pysot"
    csrt = data["trackers"]["csrt"]
    assert set(csrt) == {"success_auc", "precision_20", "norm_precision_20", "fps", "sequences", "attributes"}
    assert csrt["sequences"] == 3 and csrt["fps"] > 1 and 0 < csrt["success_auc"] < 1
    assert set(csrt["attributes"]["ARV"]) == {"success_auc", "precision_20", "sequences"}
    for name in ("DTB70_success.png", "DTB70_success.pdf", "DTB70_precision.png", "DTB70_precision.pdf"):
        assert (plots / name).stat().st_size > 5000, name
    assert (plots / "DTB70_success.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "pysot" in (tmp_path / "r.md").read_text() and "pysot" in (tmp_path / "r.tex").read_text()


def test_eval_several_datasets_adds_the_mean_sorted_by_auc(tmp_path, capsys):
    annotations = shared_path("data", "benchmarks", "annotations")
    results = shared_path("data", "benchmarks", "results")
    json_path = tmp_path / "m.json"
    capsys.readouterr()
    assert main(["eval", "--dataset", "UAV123_10fps", "--dataset", "UAV20L", "--root", str(annotations),
                 "--results", str(results), "--trackers", "KCF", "BACF", "ARCF", "AutoTrack", "ECO_HC", "--json", str(json_path)]) == 0
    out = capsys.readouterr().out
    assert out.count("convention: hift") == 3 and "mean(UAV123_10fps, UAV20L)" in out
    data = json.loads(json_path.read_text())
    assert [d["dataset"] for d in data["datasets"]] == ["UAV123_10fps", "UAV20L"]
    mean = data["mean"]["trackers"]
    for name in ("KCF", "BACF", "ARCF"):
        expected = np.mean([d["trackers"][name]["success_auc"] for d in data["datasets"]])
        assert mean[name]["success_auc"] == pytest.approx(expected)
    table = out.split("mean(UAV123_10fps, UAV20L)")[1]
    order = sorted(mean, key=lambda n: -mean[n]["success_auc"])
    assert order != sorted(order)                      # AUC order is not the alphabetical one
    assert [table.index("\n" + n + " ") for n in order] == sorted(table.index("\n" + n + " ") for n in order)


def test_user_errors_are_one_line(tmp_path, capsys):
    root = shared_path("data", "benchmarks", "DTB70")
    bad = tmp_path / "DTB70" / "x"
    bad.mkdir(parents=True)
    (bad / "Gull2.txt").write_text("1,2,3,4\nthis is not a box\n")
    assert main(["eval", "--dataset", "DTB70", "--root", str(root), "--results", str(tmp_path),
                 "--sequences", "Gull2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("hift: error: ") and "Gull2.txt:2" in err[-1]
    assert main(["test", "--dataset", "DTB70", "--root", str(tmp_path / "none"), "--tracker", "kcf",
                 "--results", str(tmp_path)]) == 2
    assert main(["test", "--dataset", "DTB70", "--root", str(root), "--tracker", "kcf", "--weights", "w.pth",
                 "--results", str(tmp_path)]) == 2
