"""Validation during training scores like ``hift eval`` (its default ``hift`` convention), so the
checkpoint kept as ``best.pt`` is the one ``hift eval`` would rank first."""

import numpy as np
import pytest

from hift.evaluation.conventions import score_sequence
from hift.training.loop import SequenceValidator, success_auc


def test_validation_auc_is_hift_eval_success_with_invalid_frames_in_the_denominator():
    gt = np.array([[10, 10, 20, 20], [12, 10, 20, 20], [np.nan] * 4, [0, 0, 10, 10]], dtype=float)
    # a perfect run: IoU 1 on the 3 valid frames (no IoU exceeds the threshold 1), the NaN frame
    # fails every threshold and stays in the denominator
    assert success_auc(gt, gt) == pytest.approx(3 / 4 * 20 / 21)
    shifted = gt + np.array([10, 0, 0, 0])  # IoU 1/3, 1/3, (no ground truth), 0
    assert success_auc(shifted, gt) == pytest.approx(7 * (2 / 4) / 21)  # thresholds 0 .. 0.30 by 2 of 4 frames
    rng = np.random.default_rng(0)
    noisy = gt + rng.normal(0, 3, gt.shape)
    assert success_auc(noisy, gt) == score_sequence(noisy, gt, "hift").success_auc


def test_sequence_validator_scores_each_sequence_like_hift_eval(tmp_path):
    """The validator's mean AUC over a folder set equals hift eval's per-sequence hift scores of the
    same tracker boxes; a zero-size ground-truth frame counts against the run."""
    import cv2
    import torch

    from hift.data.synthetic import make_sequence
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model
    from hift.tracking.run import run_tracker
    from hift.tracking.tracker import HiFTTracker
    from hift.training.config import ValidationConfig

    torch.manual_seed(0)
    frames, boxes = make_sequence(3, 6, (120, 160))
    boxes = np.asarray(boxes, dtype=np.float64)
    boxes[4] = [boxes[4][0], boxes[4][1], 0, 0]  # an invalid annotation
    folder = tmp_path / "val" / "seq0"
    (folder / "img").mkdir(parents=True)
    for index, frame in enumerate(frames):
        cv2.imwrite(str(folder / "img" / f"{index:04d}.png"), frame)
    np.savetxt(folder / "groundtruth.txt", boxes, delimiter=",", fmt="%.3f")
    model = build_model(ModelConfig(modulation_layout="fixed")).eval()
    validator = SequenceValidator(ValidationConfig(root=str(tmp_path / "val"), sequences=0, frames=0))
    auc = validator(model, torch.device("cpu"))
    gt = np.loadtxt(folder / "groundtruth.txt", delimiter=",")
    images = [cv2.imread(str(folder / "img" / f"{i:04d}.png")) for i in range(len(frames))]
    run = run_tracker(HiFTTracker(model, device="cpu"), enumerate(images), gt[0])
    expected = score_sequence(np.asarray(run.boxes, dtype=np.float64), gt, "hift").success_auc
    assert auc == pytest.approx(expected, abs=1e-9)
    assert auc <= 5 / 6 * 20 / 21 + 1e-12  # the zero-size frame fails every threshold
