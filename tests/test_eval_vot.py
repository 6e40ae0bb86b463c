"""The VOT reset protocol and its measures against vot-toolkit 0.9 (PyPI ``vot-toolkit``, a test
dependency): pixel overlaps of rectangles, polygons and empty regions, accuracy, robustness and EAO
computed by vot-toolkit's own analysis functions on the trajectories of hift's reset loop, on
sequences with failures, polygons and NaN (no target) frames."""

from __future__ import annotations

import types

import numpy as np
import pytest

from hift.evaluation import vot

pytest.importorskip("vot.analysis.supervised", reason="needs vot-toolkit (pip install vot-toolkit)")
from vot.analysis import supervised as vs  # noqa: E402
from vot.region import Special  # noqa: E402
from vot.region.raster import calculate_overlap  # noqa: E402
from vot.region.shapes import Polygon, Rectangle  # noqa: E402

SIZE = (320, 240)
TOLERANCE = 1e-6


def to_vot(region):
    """hift's region (None, (4,) rectangle, (N, 2) polygon) or trajectory code as a vot-toolkit region."""
    if region is None:
        return Special(0)
    if isinstance(region, (int, np.integer)):
        return Special(int(region))
    if region.ndim == 1:
        return Rectangle(*region)
    return Polygon([tuple(p) for p in region])


def rotated(cx, cy, w, h, angle):
    c, s = np.cos(angle), np.sin(angle)
    corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    return corners @ np.array([[c, s], [-s, c]]) + [cx, cy]


def random_region(rng):
    kind = rng.integers(0, 5)
    if kind == 0:
        return None
    if kind <= 2:
        return np.array([rng.uniform(-40, 330), rng.uniform(-40, 250), rng.uniform(0, 90), rng.uniform(0, 90)])
    return rotated(rng.uniform(-20, 340), rng.uniform(-20, 260), rng.uniform(2, 80), rng.uniform(2, 80),
                   rng.uniform(0, np.pi))


def test_overlap_equals_vot_toolkit_on_rectangles_polygons_and_empty_regions():
    rng = np.random.default_rng(0)
    pairs = [(random_region(rng), random_region(rng)) for _ in range(600)]
    pairs += [(np.array([10.0, 10, 20, 20]), np.array([10.0, 10, 20, 20])), (None, None),
              (np.array([300.0, 200, 50, 50]), np.array([310.0, 230, 40, 40])),
              (rotated(100, 100, 40, 20, 0.3), np.array([80.0, 90, 40, 20]))]
    for a, b in pairs:
        for size in (SIZE, None):
            assert vot.overlap(a, b, size) == pytest.approx(calculate_overlap(to_vot(a), to_vot(b), size), abs=1e-12), (a, b, size)


class ScriptedTracker:
    """Follows the ground truth's bounding box (frames are indices) with noise; lost on scripted frames."""

    def __init__(self, regions, lost, seed):
        self.regions, self.lost, self.rng = regions, set(lost), int(seed)

    def init(self, frame, box):
        self.box = np.asarray(box, float)

    def update(self, frame):
        if frame in self.lost:
            return (290.0, 5.0, 10.0, 10.0), 0.0
        truth = vot.as_rectangle(self.regions[frame])
        if truth is not None:  # the noise depends on the frame only: two runs see the same outputs
            self.box = truth + np.random.default_rng(self.rng + frame).normal(0, 2.0, 4)
        return tuple(self.box), 1.0


def make_sequence(rng, n, polygons, missing):
    centre = np.cumsum(rng.normal(0, 1.5, (n, 2)), axis=0) + [160, 120]
    regions = []
    for k in range(n):
        cx, cy = np.clip(centre[k], 40, 280)
        w, h = 40 + 10 * np.sin(k / 20), 30 + 5 * np.cos(k / 15)
        regions.append(rotated(cx, cy, w, h, 0.2 + k / 200) if polygons else np.array([cx - w / 2, cy - h / 2, w, h]))
    for k in rng.choice(np.arange(20, n), missing, replace=False):
        regions[k] = None  # no target: any prediction overlaps 0 there
    return regions


@pytest.fixture(scope="module")
def runs():
    rng = np.random.default_rng(11)
    out = []
    for n, polygons, lost, missing in ((150, False, [30, 31, 90], 4), (400, True, [60, 200, 202, 330], 3),
                                       (420, False, [], 0)):
        regions = make_sequence(rng, n, polygons, missing)
        repetitions = [vot.run_supervised(ScriptedTracker(regions, lost, 1000 * r), list(range(n)), regions, SIZE)[0]
                       for r in range(2)]
        out.append((regions, repetitions))
    return out


def test_reset_loop_marks_failures_and_reinitialises_five_frames_later(runs):
    regions, repetitions = runs[0]
    trajectory = repetitions[0]
    assert trajectory[0] == vot.INITIALIZATION and trajectory[30] == vot.FAILURE
    assert all(trajectory[k] == vot.UNKNOWN for k in range(31, 35)) and trajectory[35] == vot.INITIALIZATION
    failures = [k for k, e in enumerate(trajectory) if isinstance(e, int) and e == vot.FAILURE]
    assert len(failures) >= 2
    for k in failures:  # the frames after a failure are not tracked; re-initialised 5 frames later
        assert all(trajectory[j] == vot.UNKNOWN for j in range(k + 1, min(k + 5, len(trajectory))))
        if k + 5 < len(trajectory) and regions[k + 5] is not None:
            assert trajectory[k + 5] == vot.INITIALIZATION
    text = vot.format_trajectory(trajectory)
    parsed = vot.parse_trajectory(text)
    assert [e if isinstance(e, int) else "box" for e in parsed] == [e if isinstance(e, int) else "box" for e in trajectory]
    assert all(trajectory[k] == vot.FAILURE for k in range(1, len(regions))
               if regions[k] is None and not isinstance(trajectory[k - 1], int))  # no target: overlap 0


class FakeSequence:
    def __init__(self, regions):
        self._gt = [to_vot(r) for r in regions]
        self.size = SIZE

    def groundtruth(self):
        return self._gt

    def __len__(self):
        return len(self._gt)


class FakeTrajectory:
    def __init__(self, entries):
        self._regions = [to_vot(e) for e in entries]

    def regions(self):
        return self._regions


def test_accuracy_robustness_and_eao_equal_vot_toolkit(runs):
    sequences = [FakeSequence(regions) for regions, _ in runs]
    by_sequence = {id(s): [FakeTrajectory(t) for t in reps] for s, (_, reps) in zip(sequences, runs)}
    experiment = types.SimpleNamespace(gather=lambda tracker, sequence: by_sequence[id(sequence)])
    ar = types.SimpleNamespace(burnin=10, ignore_unknown=True, bounded=True, sensitivity=30)
    theirs = [vs.AccuracyRobustness.subcompute(ar, experiment, None, s, []) for s in sequences]
    average = vs.AverageAccuracyRobustness.aggregate(types.SimpleNamespace(analysis=ar), None, sequences, theirs)
    curve = vs.EAOCurve.subcompute(types.SimpleNamespace(bounded=True), experiment, None, sequences, [])[0]
    ours = [vot.score_sequence(reps, regions, SIZE) for regions, reps in runs]
    for mine, (accuracy, failures, _, length) in zip(ours, theirs):
        assert mine.accuracy == pytest.approx(accuracy, abs=TOLERANCE) and mine.failures == failures
        assert mine.length == length
    measures = vot.aggregate(ours)
    assert measures["accuracy"] == pytest.approx(average[0], abs=TOLERANCE)
    assert measures["robustness"] == pytest.approx(average[1], abs=TOLERANCE)
    np.testing.assert_allclose(measures["eao_curve"], curve, rtol=0, atol=TOLERANCE)
    assert measures["eao"] == pytest.approx(float(np.mean(curve[100:357])), abs=TOLERANCE)
    assert measures["failures"] > 4 and 0 < measures["eao"] < measures["accuracy"]


def test_ground_truth_lines_as_vot_writes_them(tmp_path):
    path = tmp_path / "groundtruth.txt"
    path.write_text("10,20,30,40\n1,2,3,2,3,4,1,4\nnan,nan,nan,nan\n")
    regions = vot.read_regions(path)
    assert regions[0].tolist() == [10, 20, 30, 40] and regions[1].shape == (4, 2) and regions[2] is None
    assert vot.as_rectangle(regions[1]).tolist() == [1, 2, 2, 2]


def test_hift_test_protocol_vot_and_eval_on_a_vot_dataset(tmp_path, capsys):
    """``hift test --protocol vot`` writes vot-toolkit's trajectory layout; ``hift eval --convention vot``
    scores it with the same numbers as :func:`vot.score_sequence`, naming the convention."""
    import json

    import cv2

    from hift.cli.main import main

    root = tmp_path / "vot2018"
    for name in ("seqa", "seqb"):
        (root / name / "color").mkdir(parents=True)
        lines = []
        for k in range(24):
            image = np.full((96, 128, 3), 40, np.uint8)
            x = 30 + 2 * k if name == "seqa" else 60 - (k % 12) * 4
            cv2.rectangle(image, (x, 30), (x + 24, 54), (230, 200, 60), -1)
            cv2.imwrite(str(root / name / "color" / f"{k + 1:08d}.jpg"), image)
            corners = rotated(x + 12, 42, 24, 24, 0.05)
            lines.append("nan,nan,nan,nan" if k == 15 else ",".join(f"{v:.2f}" for v in corners.ravel()))
        (root / name / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    (root / "list.txt").write_text("seqa\nseqb\n")
    results = tmp_path / "results"
    assert main(["test", "--protocol", "vot", "--dataset", "VOT2018", "--root", str(root), "--tracker", "kcf",
                 "--results", str(results), "--quiet"]) == 0
    trajectory = results / "VOT2018" / "kcf" / "baseline" / "seqa" / "seqa_001.txt"
    entries = vot.parse_trajectory(trajectory.read_text())
    assert len(entries) == 24 and entries[0] == vot.INITIALIZATION and entries[15] == vot.FAILURE  # no target
    assert main(["eval", "--convention", "vot", "--dataset", "VOT2018", "--root", str(root), "--results",
                 str(results), "--json", str(tmp_path / "r.json"), "--quiet"]) == 0
    assert "convention: vot" in capsys.readouterr().out
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["convention"] == "vot" and set(data["measures"]) == {"eao", "accuracy", "robustness", "failures", "fps"}
    benchmark = vot.load_vot("VOT2018", root)
    expected = vot.aggregate([vot.score_sequence([vot.parse_trajectory(
        (results / "VOT2018" / "kcf" / "baseline" / s.name / f"{s.name}_001.txt").read_text())], s.regions, s.size)
        for s in benchmark])
    for key in ("accuracy", "robustness", "failures", "eao"):
        # 24 frames: the EAO interval 100..356 is beyond the runs: NaN in vot-toolkit, null in the JSON
        if key == "eao":
            assert np.isnan(expected[key]) and data["trackers"]["kcf"][key] is None
        else:
            assert data["trackers"]["kcf"][key] == pytest.approx(expected[key], abs=1e-12), key
    assert data["trackers"]["kcf"]["fps"] > 0
    # an interval the runs reach: EAO as computed from the same trajectories
    assert main(["eval", "--convention", "vot", "--dataset", "VOT2018", "--root", str(root), "--results",
                 str(results), "--json", str(tmp_path / "r2.json"), "--eao-interval", "2,10", "--quiet"]) == 0
    expected = vot.aggregate([vot.score_sequence([vot.parse_trajectory(
        (results / "VOT2018" / "kcf" / "baseline" / s.name / f"{s.name}_001.txt").read_text())], s.regions, s.size)
        for s in benchmark], (2, 10))
    eao = json.loads((tmp_path / "r2.json").read_text())["trackers"]["kcf"]["eao"]
    assert 0 < eao <= 1 and eao == pytest.approx(expected["eao"], abs=1e-12)
    assert main(["eval", "--convention", "vot", "--dataset", "VOT2018", "--root", str(root), "--results",
                 str(results), "--eao-interval", "10,2"]) == 2


class SupervisedSequence:
    """What SupervisedExperiment.execute reads of a sequence; a frame is its index."""

    name, size = "s", SIZE

    def __init__(self, regions):
        self._gt = [to_vot(r) for r in regions]

    def __len__(self):
        return len(self._gt)

    def objects(self):
        return [0]

    def frame(self, index):
        return index

    def groundtruth(self, index):
        return self._gt[index]


def test_reset_loop_equals_vot_toolkits_supervised_experiment(runs, monkeypatch):
    """vot-toolkit's own ``SupervisedExperiment.execute`` (failure = overlap <= 0, 5 frames skipped)
    driving the same scripted tracker gives the trajectory of hift's loop, frame by frame."""
    from vot.experiment.multirun import SupervisedExperiment
    from vot.tracker import OnlineTrackerRuntime, Trajectory

    class Runtime(OnlineTrackerRuntime):
        def __init__(self, tracker):
            self.scripted = tracker

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def stop(self):
            pass

        def restart(self):
            pass

        def initialize(self, frame, new=None):
            rect = Rectangle.convert(new) if not isinstance(new, Rectangle) else new
            self.scripted.init(frame, (rect.x, rect.y, rect.width, rect.height))
            return None, 0.0

        def update(self, frame, new=None):
            box, _ = self.scripted.update(frame)
            return types.SimpleNamespace(region=Rectangle(*box), properties={}), 0.0

    written = []
    monkeypatch.setattr(Trajectory, "write", lambda self, results, name: written.append(self.regions()))
    monkeypatch.setattr(Trajectory, "exists", classmethod(lambda cls, results, name: False))
    lost_of = ([30, 31, 90], [60, 200, 202, 330], [])
    for (regions, repetitions), lost in zip(runs, lost_of):
        sequence = SupervisedSequence(regions)
        for r, ours in enumerate(repetitions):
            runtime = Runtime(ScriptedTracker(regions, lost, 1000 * r))
            experiment = types.SimpleNamespace(
                results=lambda t, s: None, _get_runtime=lambda t, s, rt=runtime: rt, repetitions=1,
                _can_stop=lambda t, s: False, _get_initialization=lambda s, k: s.groundtruth(k),
                skip_initialize=5, skip_tags=[], failure_overlap=0.0)
            written.clear()
            SupervisedExperiment.execute(experiment, None, sequence)
            theirs = written[0]
            assert len(theirs) == len(ours)
            for k, (mine, their) in enumerate(zip(ours, theirs)):
                if isinstance(mine, int):
                    assert isinstance(their, Special) and their.code == mine, k
                else:
                    assert isinstance(their, Rectangle), k
                    np.testing.assert_allclose([their.x, their.y, their.width, their.height], mine, atol=1e-9)
