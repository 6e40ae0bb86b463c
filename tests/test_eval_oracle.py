"""Oracle rows of `hift eval --oracle`: a tracker's boxes with the ground truth's size or centre."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from conftest import shared_path
from hift.cli.main import main
from hift.errors import InputError
from hift.evaluation import conventions as conv
from hift.evaluation.oracle import apply_oracle, with_ground_truth_centre, with_ground_truth_size

GT = np.array([[10.0, 20.0, 30.0, 40.0], [50.0, 60.0, 8.0, 6.0], [np.nan] * 4, [5.0, 5.0, 0.0, 9.0]])
BOXES = np.array([[14.0, 18.0, 20.0, 50.0], [40.0, 70.0, 16.0, 2.0], [1.0, 2.0, 3.0, 4.0], [7.0, 7.0, 7.0, 7.0]])


def _centres(boxes):
    return boxes[:, :2] + boxes[:, 2:] / 2


def test_ground_truth_size_keeps_the_centre_and_takes_the_size():
    out = with_ground_truth_size(BOXES, GT)
    assert np.allclose(_centres(out[:2]), _centres(BOXES[:2])) and np.array_equal(out[:2, 2:], GT[:2, 2:])
    # no usable ground truth (NaN, zero width): the tracker's box as it was
    assert np.array_equal(out[2:], BOXES[2:])
    # the pysot/got10k centre x + (w - 1) / 2 is kept too, so precision does not move
    assert np.allclose(conv.box_centres(out[:2]), conv.box_centres(BOXES[:2]))


def test_ground_truth_centre_keeps_the_size_and_takes_the_centre():
    out = with_ground_truth_centre(BOXES, GT)
    assert np.allclose(_centres(out[:2]), _centres(GT[:2])) and np.array_equal(out[:2, 2:], BOXES[:2, 2:])
    assert np.array_equal(out[2:], BOXES[2:])
    lost = BOXES.copy()
    lost[0] = np.nan                                  # no box from the tracker: none from the oracle
    assert np.isnan(with_ground_truth_centre(lost, GT)[0]).all()


def test_oracles_score_what_they_fix():
    gt = np.array([[100.0, 80.0, 40.0, 30.0]] * 5)
    doubled = np.array([[80.0, 65.0, 80.0, 60.0]] * 5)       # right centre, twice the size: IoU 0.25
    shifted = gt + [[12.0, -9.0, 0.0, 0.0]]                  # right size, off centre
    perfect = conv.score_sequence(gt, gt).success_auc
    assert conv.score_sequence(doubled, gt).success_auc < 0.3 * perfect
    assert conv.score_sequence(with_ground_truth_size(doubled, gt), gt).success_auc == pytest.approx(perfect)
    assert conv.score_sequence(with_ground_truth_centre(doubled, gt), gt).success_auc == pytest.approx(
        conv.score_sequence(doubled, gt).success_auc)
    assert conv.score_sequence(with_ground_truth_centre(shifted, gt), gt).success_auc == pytest.approx(perfect)


def test_lengths_and_names_are_checked():
    with pytest.raises(InputError, match="3 result boxes for 4"):
        with_ground_truth_size(BOXES[:3], GT)
    with pytest.raises(InputError, match="unknown oracle 'gt_scale'"):
        apply_oracle("gt_scale", BOXES, GT)
    # a result file longer than its annotation (pytracking scores files as written): the common frames
    longer = np.vstack([BOXES, [[1.0, 1.0, 1.0, 1.0]]])
    out = apply_oracle("gt_size", longer, GT)
    assert np.array_equal(out[:4], with_ground_truth_size(BOXES, GT)) and np.array_equal(out[4], longer[4])


def test_eval_oracle_rows_on_published_results(tmp_path, capsys):
    annotations = shared_path("data", "benchmarks", "annotations", "UAV20L")
    results = tmp_path / "results"
    for name in ("KCF", "ECO_HC"):        # the published raw results, with a speed file per sequence
        shutil.copytree(shared_path("data", "benchmarks", "results", "UAV20L", name), results / "UAV20L" / name)
        for path in list((results / "UAV20L" / name).glob("*.txt")):
            lines = len(path.read_text().splitlines())
            path.with_name(path.stem + "_time.txt").write_text("0.01\n" * lines)
    json_path = tmp_path / "o.json"
    capsys.readouterr()
    assert main(["eval", "--dataset", "UAV20L", "--root", str(annotations), "--results", str(results),
                 "--tracker", "KCF,ECO_HC", "--oracle", "--json", str(json_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    scores = json.loads(json_path.read_text())["trackers"]
    assert set(scores) == {"KCF", "ECO_HC", "KCF+gt_size", "KCF+gt_centre", "ECO_HC+gt_size", "ECO_HC+gt_centre"}
    for name in ("KCF", "ECO_HC"):
        tracker, size, centre = scores[name], scores[name + "+gt_size"], scores[name + "+gt_centre"]
        assert size["fps"] is None and centre["fps"] is None and tracker["fps"] > 0
        assert size["precision_20"] == pytest.approx(tracker["precision_20"], abs=1e-12)   # centres kept
        assert centre["precision_20"] == pytest.approx(1.0)        # every box is centred on the target
        assert size["success_auc"] > tracker["success_auc"] and centre["success_auc"] > tracker["success_auc"]
        assert f"{name}+gt_centre" in out
    assert main(["eval", "--dataset", "UAV20L", "--root", str(annotations), "--results", str(results),
                 "--tracker", "KCF", "--oracle", "--convention", "got10k_ao", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "one-pass conventions" in err[0] and "got10k_ao" in err[0]
