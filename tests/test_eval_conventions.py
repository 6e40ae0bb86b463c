"""The three OPE conventions against independent implementations and published reference numbers.

- got10k: its own experiment code (``ExperimentOTB``/``ExperimentUAV123``/``ExperimentDTB70`` from
  got10k 0.1.3) on the stored raw results and on synthetic edge cases;
- hift and pysot: ``shared/data/benchmarks/results/SCORES.md`` to 1e-3 as printed, and a small
  independent implementation written here (corner form, sorting instead of thresholds loops) to 1e-6.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path
from hift.errors import InputError
from hift.evaluation import conventions as conv
from hift.evaluation.benchmarks import load_benchmark
from hift.evaluation.report import evaluate
from hift.evaluation.results import write_boxes

DATASETS = ("DTB70", "UAV123_10fps", "UAV20L")


# --- an independent implementation of the hift / pysot rules -----------------------------------

def independent_scores(result, gt, rule):
    """Per-sequence (success curve, precision curve) under ``rule`` in 'hift' / 'pysot', written afresh."""
    result = np.asarray(result, float)
    gt = np.asarray(gt, float)
    n = len(gt)
    gx1, gy1 = gt[:, 0], gt[:, 1]
    gx2, gy2 = gt[:, 0] + gt[:, 2], gt[:, 1] + gt[:, 3]
    rx1, ry1 = result[:, 0], result[:, 1]
    rx2, ry2 = result[:, 0] + result[:, 2], result[:, 1] + result[:, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        iw = np.clip(np.minimum(gx2, rx2) - np.maximum(gx1, rx1), 0, None)
        ih = np.clip(np.minimum(gy2, ry2) - np.maximum(gy1, ry1), 0, None)
        inter = iw * ih
        iou = inter / (gt[:, 2] * gt[:, 3] + result[:, 2] * result[:, 3] - inter)
        iou = np.clip(iou, 0, 1)
        if rule == "pysot":
            scored = (gt[:, 0] > 0) & (gt[:, 1] > 0) & (gt[:, 2] > 0) & (gt[:, 3] > 0)
        else:
            scored = (gt[:, 2] > 0) & (gt[:, 3] > 0)
        iou = np.where(scored & ~np.isnan(iou), iou, -1.0)
        gcx, gcy = gt[:, 0] + (gt[:, 2] - 1) / 2, gt[:, 1] + (gt[:, 3] - 1) / 2
        rcx, rcy = result[:, 0] + (result[:, 2] - 1) / 2, result[:, 1] + (result[:, 3] - 1) / 2
        dist = np.hypot(gcx - rcx, gcy - rcy)
    dist = np.where((gcx > 0) & (gcy > 0), dist, -1.0)
    dist = np.where(np.isnan(dist), np.inf, dist)   # a NaN result never hits
    ious = np.sort(iou)
    dists = np.sort(dist)
    success = np.array([n - np.searchsorted(ious, 0.05 * k, side="right") for k in range(21)]) / n
    precision = np.array([np.searchsorted(dists, d, side="right") for d in range(51)]) / n
    return success, precision


# --- SCORES.md --------------------------------------------------------------------------------

def read_scores_md(path: Path):
    """{dataset: {tracker: (auc, precision)}} from the tables of SCORES.md."""
    tables, dataset = {}, None
    for line in path.read_text().splitlines():
        heading = re.match(r"## (\S+) \(\d+ sequences\)", line)
        if heading:
            dataset = heading.group(1)
            tables[dataset] = {}
            continue
        row = re.match(r"\| ([^|]+?) \| ([01]\.\d{3}) \| ([01]\.\d{3}) \|", line)
        if row and dataset:
            tables[dataset][row.group(1)] = (float(row.group(2)), float(row.group(3)))
    return tables


@pytest.fixture(scope="module")
def raw():
    """Benchmarks (annotations only) and the raw results folder in shared."""
    annotations = shared_path("data", "benchmarks", "annotations")
    results = shared_path("data", "benchmarks", "results")
    benchmarks = {d: load_benchmark(d, annotations / d, frames=False) for d in DATASETS}
    return benchmarks, results


@pytest.fixture(scope="module")
def reports(raw):
    benchmarks, results = raw
    return {(d, c): evaluate(benchmarks[d], results, convention=c) for d in DATASETS for c in conv.CONVENTIONS}


def test_scores_md_matches_hift_and_pysot_as_printed(raw, reports):
    tables = read_scores_md(raw[1] / "SCORES.md")
    assert set(tables) == set(DATASETS)
    checked = 0
    for dataset, rows in tables.items():
        assert rows, dataset
        for convention in ("hift", "pysot"):
            report = reports[(dataset, convention)]
            assert set(report.trackers) == set(rows)
            for tracker, (auc, precision) in rows.items():
                scores = report.trackers[tracker]
                assert round(scores.success_auc, 3) == pytest.approx(auc, abs=1e-9), (dataset, tracker, convention)
                assert round(scores.precision_20, 3) == pytest.approx(precision, abs=1e-9), (dataset, tracker, convention)
                checked += 1
    assert checked == 2 * 19


def test_hift_and_pysot_match_independent_implementation(raw, reports):
    benchmarks, results = raw
    from hift.evaluation.results import read_boxes

    for dataset in DATASETS:
        benchmark = benchmarks[dataset]
        for tracker in reports[(dataset, "hift")].trackers:
            boxes = {s.name: read_boxes(results / dataset / tracker / f"{s.name}.txt") for s in benchmark}
            for rule in ("hift", "pysot"):
                curves = [independent_scores(boxes[s.name], s.ground_truth, rule) for s in benchmark]
                auc = np.mean([c[0].mean() for c in curves])
                precision = np.mean([c[1][20] for c in curves])
                ours = reports[(dataset, rule)].trackers[tracker]
                assert ours.success_auc == pytest.approx(auc, abs=1e-6), (dataset, tracker, rule)
                assert ours.precision_20 == pytest.approx(precision, abs=1e-6), (dataset, tracker, rule)
                assert np.allclose(ours.overall.precision_curve, np.mean([c[1] for c in curves], axis=0), atol=1e-6)


def test_conventions_differ_on_raw_results_but_not_at_three_decimals_for_hift_pysot(reports):
    # SCORES.md: hift and pysot agree to 3 decimals on these files and differ from the 4th on;
    # got10k differs visibly on the UAV123 family (NaN frames dropped).
    differs = any(abs(reports[(d, "hift")].trackers[t].success_auc - reports[(d, "pysot")].trackers[t].success_auc) > 0
                  for d in DATASETS for t in reports[(d, "hift")].trackers)
    assert differs
    t = "AutoTrack"
    assert abs(reports[("UAV20L", "got10k")].trackers[t].precision_20 - reports[("UAV20L", "hift")].trackers[t].precision_20) > 0.01


# --- got10k's own experiment code ----------------------------------------------------------------

class FakeDataset:
    """What got10k's ExperimentOTB.report needs of a dataset: seq_names, len, iteration."""

    def __init__(self, names, annos):
        self.seq_names = list(names)
        self._annos = list(annos)

    def __len__(self):
        return len(self.seq_names)

    def __iter__(self):
        for anno in self._annos:
            yield [], anno.copy()

    def __getitem__(self, index):
        return [], self._annos[index].copy()


def got10k_report(dataset, names, annos, result_dir, report_dir, trackers):
    """got10k 0.1.3's report() for ``dataset`` with our files, plots switched off."""
    pytest.importorskip("six")
    from got10k.experiments import ExperimentDTB70, ExperimentOTB, ExperimentUAV123

    cls = {"DTB70": ExperimentDTB70, "UAV123_10fps": ExperimentUAV123, "UAV20L": ExperimentUAV123,
           "UAV123": ExperimentUAV123}.get(dataset, ExperimentOTB)
    experiment = cls.__new__(cls)            # its __init__ wants the frames; report() needs none
    experiment.dataset = FakeDataset(names, annos)
    experiment.result_dir = str(result_dir)
    experiment.report_dir = str(report_dir)
    experiment.nbins_iou = 21
    experiment.nbins_ce = 51
    experiment.plot_curves = lambda names: None
    return experiment.report(list(trackers))


def test_got10k_convention_equals_got10k_experiments_on_raw_results(raw, reports, tmp_path):
    benchmarks, results = raw
    for dataset in DATASETS:
        benchmark = benchmarks[dataset]
        trackers = sorted(reports[(dataset, "got10k")].trackers)
        theirs = got10k_report(dataset, benchmark.names, [s.ground_truth for s in benchmark],
                               results / dataset, tmp_path / dataset, trackers)
        for tracker in trackers:
            ours = reports[(dataset, "got10k")].trackers[tracker]
            overall = theirs[tracker]["overall"]
            assert ours.success_auc == pytest.approx(overall["success_score"], abs=1e-12), (dataset, tracker)
            assert ours.precision_20 == pytest.approx(overall["precision_score"], abs=1e-12), (dataset, tracker)
            assert np.allclose(ours.overall.success_curve, overall["success_curve"], atol=1e-12)


def edge_case_sequences():
    """Ground truth and results with NaN rows, zero boxes and boxes touching the image border."""
    rng = np.random.default_rng(7)
    gt = np.column_stack([rng.uniform(0, 200, 60), rng.uniform(0, 150, 60), rng.uniform(5, 60, 60), rng.uniform(5, 60, 60)])
    gt[3] = np.nan                       # target absent
    gt[4] = [0, 0, 0, 0]                 # zero box (DCFTracking4UAV style)
    gt[5] = [0, 40, 30, 20]              # touching the left border
    gt[6] = [50, 0, 30, 20]              # touching the top border
    gt[7] = [0, 0, 25, 25]               # top-left corner
    gt[8] = [10, 10, 0, 12]              # zero width
    gt[9] = [0.4, 0.2, 1.0, 1.0]         # centre at (0.4, 0.2): positive, tiny box
    gt[10] = [-3, 5, 10, 10]             # partly outside: centre x = 1.5
    gt[11] = [-12, 5, 10, 10]            # outside: centre x < 0
    result = gt + rng.normal(0, 4, gt.shape)
    result[0] = gt[0] + [0.5, 0.5, 0, 0]   # HiFT's init line
    result[3] = [20, 20, 10, 10]
    result[4] = [0, 0, 0, 0]
    result[12] = np.nan                    # a tracker that wrote NaN
    result[13] = [0, 0, 0, 0]              # a tracker that lost the target
    result[14] = [gt[14, 0], gt[14, 1], 0, 0]
    result[5] = gt[5]                      # exact match at the border
    gt2 = gt[::-1].copy()
    gt2[0] = [30, 30, 40, 40]
    return {"edge1": (gt, result), "edge2": (gt2, result[::-1].copy())}


@pytest.mark.parametrize("dataset", ["DTB70", "UAV123_10fps"])
def test_got10k_convention_equals_got10k_on_edge_cases(dataset, tmp_path):
    sequences = edge_case_sequences()
    for name, (_, result) in sequences.items():
        write_boxes(tmp_path / "results" / "T" / f"{name}.txt", result)
    theirs = got10k_report(dataset, list(sequences), [g for g, _ in sequences.values()],
                           tmp_path / "results", tmp_path / "reports", ["T"])
    for name, (gt, _) in sequences.items():
        stored = np.loadtxt(tmp_path / "results" / "T" / f"{name}.txt", delimiter=",")
        ours = conv.score_sequence(stored, gt, "got10k", dataset)
        seq = theirs["T"]["seq_wise"][name]
        assert np.allclose(ours.success_curve, seq["success_curve"], atol=1e-12), name
        assert np.allclose(ours.precision_curve, seq["precision_curve"], atol=1e-12), name


def test_edge_cases_separate_the_conventions():
    gt, result = edge_case_sequences()["edge1"]
    hift, pysot = conv.score_sequence(result, gt, "hift"), conv.score_sequence(result, gt, "pysot")
    assert hift.success_auc > pysot.success_auc          # border boxes count only under hift
    assert hift.precision_20 == pysot.precision_20       # same precision rule
    otb, uav = conv.score_sequence(result, gt, "got10k", "DTB70"), conv.score_sequence(result, gt, "got10k", "UAV123")
    assert uav.n_frames == len(gt) - 1 and otb.n_frames == len(gt)


@pytest.mark.parametrize("rule", ["hift", "pysot"])
def test_hift_pysot_equal_independent_on_edge_cases(rule):
    for name, (gt, result) in edge_case_sequences().items():
        ours = conv.score_sequence(result, gt, rule)
        success, precision = independent_scores(result, gt, rule)
        assert np.allclose(ours.success_curve, success, atol=1e-12), name
        assert np.allclose(ours.precision_curve, precision, atol=1e-12), name


def test_small_case_by_hand():
    gt = np.array([[10, 10, 20, 20], [np.nan] * 4, [0, 5, 10, 10], [5, 5, 0, 10]], float)
    result = np.array([[10, 10, 20, 20], [10, 10, 20, 20], [0, 5, 10, 10], [5, 5, 10, 10]], float)
    hift = conv.score_sequence(result, gt, "hift")
    # success: frames 0 and 2 (IoU 1) pass every t < 1; NaN and w = 0 frames fail; border frame counts
    assert np.allclose(hift.success_curve[:20], 0.5) and hift.success_curve[20] == 0
    assert hift.success_auc == pytest.approx(20 * 0.5 / 21)
    # precision: NaN ground truth counts as a hit, the w = 0 frame is 5 px off
    assert hift.precision_curve[0] == 0.75 and hift.precision_20 == 1.0
    assert hift.norm_precision_20 == 0.75     # w = 0: normalised distance explodes
    pysot = conv.score_sequence(result, gt, "pysot")
    assert np.allclose(pysot.success_curve[:20], 0.25)   # x = 0 of frame 2 fails under pysot
    assert pysot.precision_20 == 1.0
    otb = conv.score_sequence(result, gt, "got10k", "DTB70")
    assert np.allclose(otb.success_curve[:20], 0.5) and otb.precision_20 == 0.75  # NaN frame fails
    uav = conv.score_sequence(result, gt, "got10k", "UAV123")
    assert np.allclose(uav.success_curve[:20], 2 / 3) and uav.precision_20 == 1.0  # NaN frame dropped


def test_absent_frames_leave_scores_but_stay_in_denominator():
    gt = np.array([[10, 10, 20, 20]] * 4, float)
    result = gt.copy()
    result[3] = [200, 200, 5, 5]
    absent = np.array([False, False, True, True])
    scores = conv.score_sequence(result, gt, "pysot", absent=absent)
    assert scores.precision_20 == 0.5 and scores.success_curve[0] == 0.5


def test_mismatched_lengths_and_unknown_convention():
    with pytest.raises(InputError):
        conv.score_sequence(np.zeros((3, 4)), np.ones((4, 4)))
    with pytest.raises(InputError, match="unknown convention"):
        conv.score_sequence(np.ones((4, 4)), np.ones((4, 4)), "otb")


def test_iou_and_centre_definitions():
    a = np.array([[0, 0, 10, 10]], float)
    b = np.array([[5, 0, 10, 10]], float)
    assert conv.box_iou(a, b)[0] == pytest.approx(50 / 150)       # no +1 pixel
    assert np.allclose(conv.box_centres(a), [[4.5, 4.5]])          # x + (w - 1) / 2
    assert len(conv.SUCCESS_THRESHOLDS) == 21 and len(conv.PRECISION_THRESHOLDS) == 51
    assert conv.PRECISION_THRESHOLDS[conv.PRECISION_AT] == 20
    assert conv.NORM_PRECISION_THRESHOLDS[conv.NORM_PRECISION_AT] == pytest.approx(0.2)


def test_mean_fps_rules():
    times = [np.array([0.1, 0.1]), np.array([0.05, 0.0])]
    assert conv.mean_fps(times, "hift") == pytest.approx(4 / 0.25)
    assert conv.mean_fps(times, "got10k") == pytest.approx((10 + 20) / 2)
    assert conv.mean_fps([], "hift") is None
