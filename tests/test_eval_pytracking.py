"""``--convention pytracking`` against the numbers pytracking's own analysis code gave.

``shared/reference/eval_pytracking.json`` holds, for the raw results in
``shared/data/benchmarks/results`` (UAV123_10fps, DTB70, UAV20L), what pytracking's
``extract_results`` + ``get_auc_curve`` / ``get_prec_curve`` computed under its ``uav`` and
default rules, with and without ``exclude_invalid_frames``: per tracker (scores and curves) and per
sequence. Every number is checked to 1e-6 (pytracking keeps float32 curves).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from conftest import shared_path
from hift.errors import InputError
from hift.evaluation import conventions as conv
from hift.evaluation import pytracking as pt
from hift.evaluation.benchmarks import load_benchmark
from hift.evaluation.report import evaluate
from hift.evaluation.results import ResultWarning, read_boxes

TOLERANCE = 1e-6
RULE_OF = {"uav": ("uav", False), "default": ("default", False),
           "uav_exclude_invalid": ("uav", True), "default_exclude_invalid": ("default", True)}


@pytest.fixture(scope="module")
def reference():
    return json.loads(shared_path("reference", "eval_pytracking.json").read_text())


@pytest.fixture(scope="module")
def raw(reference):
    annotations = shared_path("data", "benchmarks", "annotations")
    results = shared_path("data", "benchmarks", "results")
    benchmarks = {d: load_benchmark(d, annotations / d, frames=False) for d in reference["datasets"]}
    return benchmarks, results


def test_thresholds_are_pytrackings(reference):
    assert pt.SUCCESS_THRESHOLDS.tolist() == reference["success_thresholds"]
    assert pt.PRECISION_THRESHOLDS.tolist() == reference["precision_thresholds_px"]
    assert pt.NORM_PRECISION_THRESHOLDS.tolist() == reference["norm_precision_thresholds"]


def _scores(benchmark, results, dataset, tracker, rule, exclude):
    per_sequence = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResultWarning)  # NaN ground truth under the default rule
        for sequence in benchmark:
            boxes = read_boxes(results / dataset / tracker / f"{sequence.name}.txt")
            per_sequence[sequence.name] = pt.score_sequence(boxes, sequence.ground_truth, rule,
                                                            exclude_invalid=exclude)
    return per_sequence, conv.mean_scores(per_sequence.values())


@pytest.mark.parametrize("dataset", ["UAV123_10fps", "DTB70", "UAV20L"])
def test_every_number_of_the_reference(reference, raw, dataset):
    benchmarks, results = raw
    checked = 0
    for rule_name, trackers in reference["datasets"][dataset]["rules"].items():
        rule, exclude = RULE_OF[rule_name]
        for tracker, theirs in trackers.items():
            per_sequence, overall = _scores(benchmarks[dataset], results, dataset, tracker, rule, exclude)
            where = (dataset, rule_name, tracker)
            assert len(per_sequence) == theirs["n_sequences"], where
            assert overall.success_auc == pytest.approx(theirs["auc"], abs=TOLERANCE), where
            assert overall.precision_20 == pytest.approx(theirs["prec20"], abs=TOLERANCE), where
            assert overall.norm_precision_20 == pytest.approx(theirs["norm_prec20"], abs=TOLERANCE), where
            assert overall.success_curve[10] == pytest.approx(theirs["op50"], abs=TOLERANCE), where
            assert overall.average_overlap == pytest.approx(theirs["avg_overlap"], abs=TOLERANCE), where
            np.testing.assert_allclose(overall.success_curve, theirs["success_curve"], rtol=0, atol=TOLERANCE)
            np.testing.assert_allclose(overall.precision_curve, theirs["precision_curve"], rtol=0, atol=TOLERANCE)
            np.testing.assert_allclose(overall.norm_precision_curve, theirs["norm_precision_curve"],
                                       rtol=0, atol=TOLERANCE)
            assert set(per_sequence) == set(theirs["per_sequence"]), where
            for name, seq in theirs["per_sequence"].items():
                ours = per_sequence[name]
                assert ours.success_auc == pytest.approx(seq["auc"], abs=TOLERANCE), where + (name,)
                assert ours.precision_20 == pytest.approx(seq["prec20"], abs=TOLERANCE), where + (name,)
                assert ours.norm_precision_20 == pytest.approx(seq["norm_prec20"], abs=TOLERANCE), where + (name,)
                assert ours.average_overlap == pytest.approx(seq["avg_overlap"], abs=TOLERANCE), where + (name,)
                checked += 1
    assert checked == 4 * len(reference["datasets"][dataset]["rules"]["uav"]) * len(benchmarks[dataset])


@pytest.mark.parametrize("dataset, rule", [("UAV123_10fps", "uav"), ("DTB70", "default"), ("UAV20L", "uav")])
def test_hift_eval_convention_pytracking_uses_the_datasets_rule(reference, raw, dataset, rule):
    benchmarks, results = raw
    report = evaluate(benchmarks[dataset], results, convention="pytracking")
    assert report.convention == "pytracking"
    for tracker, theirs in reference["datasets"][dataset]["rules"][rule].items():
        ours = report.trackers[tracker]
        assert ours.success_auc == pytest.approx(theirs["auc"], abs=TOLERANCE), tracker
        assert ours.precision_20 == pytest.approx(theirs["prec20"], abs=TOLERANCE), tracker
        assert ours.norm_precision_20 == pytest.approx(theirs["norm_prec20"], abs=TOLERANCE), tracker


def test_rule_of_each_dataset():
    assert [pt.rule_for(d) for d in ("UAV123", "UAV123_10fps", "UAV20L")] == ["uav"] * 3
    assert pt.rule_for("LaSOT") == "lasot"
    assert {pt.rule_for(d) for d in ("DTB70", "OTB100", "GOT10k_val", "UAVDT", "VisDrone", "folder")} == {"default"}


GT = np.array([[10, 10, 20, 20], [12, 10, 20, 20], [np.nan] * 4, [0, 5, 10, 10], [20, 20, 10, 10]], float)


def test_first_frame_is_the_ground_truth_and_invalid_frames_follow_the_rule():
    pred = np.array([[0, 0, 5, 5], [12, 10, 20, 20], [1, 1, 1, 1], [0, 5, 10, 10], [200, 200, 10, 10]], float)
    uav = pt.score_sequence(pred, GT, "uav")
    # frames 0, 1 hit exactly; frame 2 (NaN) and 3 (x = 0) are invalid: IoU -1, centre error -1 under uav
    assert uav.success_curve[0] == pytest.approx(2 / 5)
    assert uav.precision_curve[0] == pytest.approx(4 / 5)
    assert uav.norm_precision_curve[0] == pytest.approx(4 / 5)
    with pytest.warns(ResultWarning, match="NaNs in annotation"):
        default = pt.score_sequence(pred, GT, "default")
    assert default.precision_curve[0] == pytest.approx(2 / 5)        # invalid frames miss outside uav
    assert default.norm_precision_curve[0] == pytest.approx(4 / 5)   # ... but hit the normalized curve
    excluded = pt.score_sequence(pred, GT, "uav", exclude_invalid=True)
    assert excluded.n_frames == 3 and excluded.precision_curve[0] == pytest.approx(4 / 3)  # can pass 1
    assert uav.average_overlap == pytest.approx(2 / 3)


def test_zero_size_carried_forward_and_lengths():
    gt = np.array([[10, 10, 20, 20]] * 4, float)
    pred = np.array([[10, 10, 20, 20], [11, 10, 20, 20], [50, 50, 0, 7], [60, 60, 7, 0]], float)
    scores = pt.score_sequence(pred, gt, "default")
    # frames 2, 3 take frame 1's box (IoU 380/420 > 0.9, 1 px off); frame 0 is the ground truth
    assert scores.success_curve[18] == 1.0 and scores.success_curve[19] == 0.25 and scores.precision_curve[1] == 1.0
    with pytest.warns(ResultWarning, match="0,0,0,0"):
        short = pt.score_sequence(pred[:2], gt, "default")
    assert short.success_curve[0] == 0.5
    assert pt.score_sequence(np.vstack([pred, pred]), gt, "default").success_auc == scores.success_auc
    with pytest.raises(InputError, match="LaSOT"):
        pt.score_sequence(pred[:2], gt, "lasot", visible=np.ones(4, bool))


def test_invalid_results_are_refused_and_lasot_visibility():
    gt = np.array([[10, 10, 20, 20]] * 3, float)
    with pytest.raises(InputError, match="NaN in the result"):
        pt.score_sequence(np.array([[10, 10, 20, 20], [np.nan] * 4, [1, 1, 1, 1]]), gt)
    with pytest.raises(InputError, match=":2: negative width"):
        pt.score_sequence(np.array([[10, 10, 20, 20], [1, 1, -1, 1], [1, 1, 1, 1]]), gt)
    pred = np.array([[10, 10, 20, 20], [10, 10, 20, 20], [10, 10, 20, 20]], float)
    lasot = pt.score_sequence(pred, gt, "lasot", visible=np.array([True, True, False]))
    assert lasot.precision_curve[-1] == pytest.approx(2 / 3) and lasot.norm_precision_curve[-1] == pytest.approx(2 / 3)


def test_cli_pytracking_names_its_convention_and_measures_everywhere(reference, tmp_path, capsys):
    from hift.cli.main import main

    annotations = shared_path("data", "benchmarks", "annotations", "DTB70")
    results = shared_path("data", "benchmarks", "results")
    out = tmp_path / "out"
    assert main(["eval", "--dataset", "DTB70", "--root", str(annotations), "--results", str(results),
                 "--convention", "pytracking", "--json", str(out / "r.json"), "--markdown", str(out / "r.md"),
                 "--latex", str(out / "r.tex"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "convention: pytracking" in printed
    for name in ("Success AUC", "Precision@20px", "Norm.Prec@0.2"):
        assert name in printed and name in (out / "r.md").read_text() and name in (out / "r.tex").read_text()
    data = json.loads((out / "r.json").read_text())
    assert data["convention"] == "pytracking" and data["measures"]["norm_precision_20"] == "Norm.Prec@0.2"
    for tracker, theirs in reference["datasets"]["DTB70"]["rules"]["default"].items():
        assert data["trackers"][tracker]["success_auc"] == pytest.approx(theirs["auc"], abs=TOLERANCE)
        assert data["trackers"][tracker]["precision_20"] == pytest.approx(theirs["prec20"], abs=TOLERANCE)
    assert "pytracking" in (out / "r.md").read_text() and "pytracking convention" in (out / "r.tex").read_text()
