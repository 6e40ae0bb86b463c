"""``--convention got10k_ao`` (AO, SR@0.5, SR@0.75, success curve) against got10k 0.1.3's own
``ExperimentGOT10k.report`` on the same files: a GOT-10k-layout validation set with absent frames,
cover labels and boxes leaving the image, and the stored raw results of the shared benchmarks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_path
from hift.cli.main import main
from hift.evaluation import got10k_metrics as g
from hift.evaluation.benchmarks import load_benchmark
from hift.evaluation.report import evaluate
from hift.evaluation.results import write_boxes

TOLERANCE = 1e-6


class FakeGot10k:
    """What ExperimentGOT10k.report reads of its dataset: names, (files, anno, meta) by index or name."""

    def __init__(self, names, annos, metas):
        self.seq_names, self._annos, self._metas = list(names), list(annos), list(metas)
        self.return_meta = True

    def __len__(self):
        return len(self.seq_names)

    def __getitem__(self, index):
        if isinstance(index, str):
            index = self.seq_names.index(index)
        return [], self._annos[index].copy(), dict(self._metas[index])

    def __iter__(self):
        return (self[i] for i in range(len(self)))


def got10k_performance(names, annos, metas, result_dir, report_dir, trackers):
    pytest.importorskip("six")
    from got10k.experiments import ExperimentGOT10k

    experiment = ExperimentGOT10k.__new__(ExperimentGOT10k)  # its __init__ wants the frames
    experiment.dataset = FakeGot10k(names, annos, metas)
    experiment.subset, experiment.nbins_iou, experiment.repetitions = "val", 101, 3
    experiment.result_dir, experiment.report_dir = str(result_dir), str(report_dir)
    experiment.plot_curves = lambda files, names: None
    return experiment.report(list(trackers))


def make_val_set(root, results, rng):
    """Three GOT-10k val sequences (1280x720) and two trackers with 3 repetitions each."""
    names, annos, metas = [], [], []
    for k in range(3):
        name = f"GOT-10k_Val_{k + 1:06d}"
        n = 40 + 10 * k
        gt = np.column_stack([rng.uniform(-20, 1200, n), rng.uniform(-20, 650, n), rng.uniform(10, 200, n),
                              rng.uniform(10, 150, n)])
        cover = rng.integers(0, 9, n)
        cover[0] = 8
        absence = (cover == 0).astype(int)
        folder = root / name
        folder.mkdir(parents=True)
        write_boxes(folder / "groundtruth.txt", gt)
        np.savetxt(folder / "absence.label", absence, fmt="%d")
        np.savetxt(folder / "cover.label", cover, fmt="%d")
        (folder / "meta_info.ini").write_text("[METAINFO]\nurl: x\nresolution: (1280, 720)\nfps: 10\n")
        stored = np.loadtxt(folder / "groundtruth.txt", delimiter=",")
        names.append(name)
        annos.append(stored)
        metas.append({"resolution": "(1280, 720)", "cover": cover.astype(float), "absence": absence.astype(float)})
        for tracker in ("A", "B"):
            for repetition in range(1, 4):
                boxes = stored + rng.normal(0, 15 if tracker == "A" else 40, stored.shape)
                boxes[0] = stored[0]
                boxes[5] = [1250, 700, 100, 100]      # leaves the image
                write_boxes(results / tracker / name / f"{name}_{repetition:03d}.txt", boxes)
            np.savetxt(results / tracker / name / f"{name}_time.txt", rng.uniform(0.01, 0.05, n))
    (root / "list.txt").write_text("\n".join(names) + "\n")
    return names, annos, metas


def test_got10k_ao_equals_experiment_got10k(tmp_path):
    rng = np.random.default_rng(3)
    root, results = tmp_path / "val", tmp_path / "results" / "GOT10k_val"
    names, annos, metas = make_val_set(root, results, rng)
    theirs = got10k_performance(names, annos, metas, results, tmp_path / "reports", ["A", "B"])
    report = evaluate(load_benchmark("GOT10k_val", root, frames=False), tmp_path / "results", convention="got10k_ao")
    for tracker in ("A", "B"):
        ours, overall = report.trackers[tracker], theirs[tracker]["overall"]
        assert ours.value("ao") == pytest.approx(overall["ao"], abs=TOLERANCE), tracker
        assert ours.value("sr_50") == pytest.approx(overall["sr"], abs=TOLERANCE), tracker
        # got10k 0.1.3 reports SR only at 0.5; its 101-point curve holds the rate at 0.75
        assert ours.value("sr_75") == pytest.approx(overall["succ_curve"][75], abs=TOLERANCE), tracker
        np.testing.assert_allclose(ours.overall.success_curve, overall["succ_curve"], rtol=0, atol=TOLERANCE)
        assert ours.fps == pytest.approx(overall["speed_fps"], rel=1e-9)
    assert report.trackers["A"].value("ao") > report.trackers["B"].value("ao")


def test_sequence_measures_equal_got10k_seq_wise(tmp_path):
    rng = np.random.default_rng(5)
    root, results = tmp_path / "val", tmp_path / "results"
    names, annos, metas = make_val_set(root, results, rng)
    theirs = got10k_performance(names, annos, metas, results, tmp_path / "reports", ["A"])
    for name, anno, meta in zip(names, annos, metas):
        files = sorted((results / "A" / name).glob(f"{name}_0*.txt"))
        ious = np.concatenate([g.sequence_ious(np.loadtxt(f, delimiter=","), anno, meta["cover"] > 0, (1280, 720))
                               for f in files])
        measures = g.pooled_measures(ious)
        assert measures["ao"] == pytest.approx(theirs["A"]["seq_wise"][name]["ao"], abs=TOLERANCE)
        assert measures["sr_50"] == pytest.approx(theirs["A"]["seq_wise"][name]["sr"], abs=TOLERANCE)


@pytest.mark.parametrize("dataset", ["DTB70", "UAV20L"])
def test_any_dataset_on_the_raw_results_equals_got10ks_rules(dataset):
    """Without cover labels or a resolution: got10k's rect_iou unbounded on frames 2.. with a finite GT."""
    pytest.importorskip("six")
    from got10k.utils.metrics import rect_iou

    annotations = shared_path("data", "benchmarks", "annotations")
    results = shared_path("data", "benchmarks", "results")
    benchmark = load_benchmark(dataset, annotations / dataset, frames=False)
    report = evaluate(benchmark, results, convention="got10k_ao")
    for tracker, ours in report.trackers.items():
        pooled = []
        for sequence in benchmark:
            boxes = np.loadtxt(results / dataset / tracker / f"{sequence.name}.txt", delimiter=",")
            gt = sequence.ground_truth
            ious = rect_iou(boxes[1:].copy(), gt[1:].copy())
            pooled.append(ious[np.all(np.isfinite(gt[1:]), axis=1)])
        ious = np.concatenate(pooled)
        assert ours.value("ao") == pytest.approx(np.mean(ious), abs=TOLERANCE), tracker
        assert ours.value("sr_50") == pytest.approx(np.mean(ious > 0.5), abs=TOLERANCE), tracker
        assert ours.value("sr_75") == pytest.approx(np.mean(ious > 0.75), abs=TOLERANCE), tracker


def test_cli_names_the_convention_in_every_output(tmp_path, capsys):
    rng = np.random.default_rng(9)
    root, results = tmp_path / "val", tmp_path / "results" / "GOT10k_val"
    make_val_set(root, results, rng)
    out = tmp_path / "out"
    assert main(["eval", "--dataset", "GOT10k_val", "--root", str(root), "--results", str(tmp_path / "results"),
                 "--convention", "got10k_ao", "--json", str(out / "r.json"), "--markdown", str(out / "r.md"),
                 "--latex", str(out / "r.tex"), "--html", str(out / "r.html"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "convention: got10k_ao" in printed and "SR@0.75" in printed and "AO" in printed
    data = json.loads((out / "r.json").read_text())
    assert data["convention"] == "got10k_ao" and set(data["measures"]) == {"ao", "sr_50", "sr_75", "fps"}
    assert set(data["trackers"]["A"]) == {"ao", "sr_50", "sr_75", "fps", "sequences", "success_curve"}
    assert len(data["trackers"]["A"]["success_curve"]) == 101
    assert "got10k_ao" in (out / "r.md").read_text() and r"got10k\_ao" in (out / "r.tex").read_text()
    page = (out / "r.html").read_text()
    assert "got10k_ao" in page and "SR@0.75" in page and "ExperimentGOT10k" in page
