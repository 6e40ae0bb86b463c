"""Faithfulness: the network, the loader and the tracker against the published implementation's
vectors in ../shared/reference (skipped with a reason when that folder is absent)."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from conftest import shared_path, track_reference_sequence
from hift.errors import CheckpointError
from hift.io.checkpoint import load_model, read_checkpoint, save_checkpoint, split_checkpoint
from hift.models.layout import ours_to_released
from hift.tracking.tracker import HiFTTracker


@pytest.fixture(scope="module")
def weights_path():
    return shared_path("reference", "official_layout_weights.pth")


@pytest.fixture(scope="module")
def model(weights_path):
    return load_model(weights_path)


@pytest.fixture(scope="module")
def reference_run():
    sequence = np.load(shared_path("reference", "sequence.npz"))
    outputs = json.loads(shared_path("reference", "tracker_outputs.json").read_text())
    return sequence["frames"], outputs


def test_released_checkpoint_loads_strictly_in_every_wrapping(weights_path, tmp_path):
    data = torch.load(weights_path, map_location="cpu", weights_only=True)
    assert set(data) == {"epoch", "state_dict"}
    variants = {
        "module_prefix.pth": {"epoch": 70, "state_dict": {"module." + k: v for k, v in data["state_dict"].items()}},
        "bare.pth": data["state_dict"],
        "bare_module.pth": {"module." + k: v for k, v in data["state_dict"].items()},
        "with_optimizer.pth": {**data, "optimizer": {"state": {}, "param_groups": []}},
    }
    reference = load_model(weights_path).state_dict()
    for name, content in variants.items():
        torch.save(content, tmp_path / name)
        loaded = load_model(tmp_path / name).state_dict()
        assert loaded.keys() == reference.keys()
        assert all(torch.equal(loaded[k], reference[k]) for k in reference), name


def test_state_dict_maps_back_to_the_released_layout(weights_path, model):
    released = torch.load(weights_path, map_location="cpu", weights_only=True)["state_dict"]
    back = ours_to_released(model.state_dict())
    assert back.keys() == released.keys()
    assert all(torch.equal(back[k], released[k]) for k in released)


@pytest.mark.parametrize("tag", ["noise", "texture"])
def test_network_outputs_match_reference(model, tag):
    vectors = np.load(shared_path("reference", "model_io.npz"))
    with torch.inference_mode():
        outputs = model(torch.from_numpy(vectors[f"{tag}_z"]), torch.from_numpy(vectors[f"{tag}_x"]))
    for key in ("cls1", "cls2", "loc"):
        reference = vectors[f"{tag}_{key}"]
        got = outputs[key].numpy()
        assert got.shape == reference.shape
        assert np.all(np.abs(got - reference) <= 1e-4 * (1 + np.abs(reference))), (key, np.abs(got - reference).max())


def test_fixed_modulation_layout_differs_from_released_behaviour(weights_path):
    # The layout quirk matters: without it the released weights give other outputs.
    from hift.io.checkpoint import load_state_strict
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    data = read_checkpoint(weights_path)
    state, _, released = split_checkpoint(data, weights_path)
    fixed = build_model(ModelConfig(modulation_layout="fixed"))
    load_state_strict(fixed, state, weights_path, released)
    vectors = np.load(shared_path("reference", "model_io.npz"))
    with torch.inference_mode():
        out = fixed.eval()(torch.from_numpy(vectors["noise_z"]), torch.from_numpy(vectors["noise_x"]))
    assert np.abs(out["cls2"].numpy() - vectors["noise_cls2"]).max() > 1e-2


def _check_run(boxes, scores, outputs):
    reference_boxes = np.array(outputs["boxes_xywh"])
    assert len(boxes) == len(reference_boxes)
    np.testing.assert_allclose(np.array(boxes), reference_boxes, atol=1e-3, rtol=0)
    for got, expected in zip(scores[1:], outputs["best_scores"][1:]):
        assert abs(got - expected) <= 1e-4


def test_tracker_reproduces_reference_boxes_and_scores(model, reference_run):
    frames, outputs = reference_run
    params = outputs["tracker_params"]
    tracker = HiFTTracker(model, device="cpu")
    assert (tracker.params.penalty_k, tracker.params.window_influence, tracker.params.lr) == (
        params["penalty_k"], params["window_influence"], params["lr"])
    assert (tracker.params.cls1_weight, tracker.params.cls2_weight) == (params["w2"], params["w3"])
    _check_run(*track_reference_sequence(tracker, frames, outputs), outputs)


def test_hift_track_cli_on_png_folder(weights_path, reference_run, tmp_path):
    frames, outputs = reference_run
    folder = tmp_path / "frames"
    folder.mkdir()
    for index, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"{index + 1:06d}.png"), frame)
    out = tmp_path / "result.txt"
    init = ",".join(repr(v) for v in outputs["init_box_xywh"])
    proc = subprocess.run([sys.executable, "-m", "hift", "track", str(folder), "--init", init, "--weights",
                           str(weights_path), "--boxes", str(out), "--device", "cpu", "--threads", "2"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "FPS" in proc.stdout.strip().splitlines()[-1]
    boxes = [tuple(float(v) for v in line.split(",")) for line in out.read_text().splitlines()]
    assert boxes[0] == tuple(outputs["init_box_xywh"])
    np.testing.assert_allclose(np.array(boxes), np.array(outputs["boxes_xywh"]), atol=1e-3, rtol=0)


def test_missing_key_gives_one_line_error(weights_path, tmp_path):
    state = dict(torch.load(weights_path, map_location="cpu", weights_only=True)["state_dict"])
    del state["grader.cls2.bias"]
    broken = tmp_path / "broken.pth"
    torch.save({"state_dict": state}, broken)
    with pytest.raises(CheckpointError) as error:
        load_model(broken)
    message = str(error.value)
    assert "\n" not in message and "grader.cls2.bias" in message and str(broken) in message
    frames_dir = tmp_path / "f"
    frames_dir.mkdir()
    cv2.imwrite(str(frames_dir / "1.png"), np.zeros((32, 32, 3), np.uint8))
    proc = subprocess.run([sys.executable, "-m", "hift", "track", str(frames_dir), "--init", "1,1,5,5",
                           "--weights", str(broken)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "grader.cls2.bias" in lines[0] and "missing key" in lines[0]


def test_hift_checkpoint_round_trip_needs_no_flags(model, tmp_path):
    path = save_checkpoint(tmp_path / "mine.pt", model, epoch=3)
    data = read_checkpoint(path)
    assert data["architecture"] == "hift" and data["model_config"]["backbone"] == "alexnet"
    again = load_model(path)
    assert all(torch.equal(again.state_dict()[k], v) for k, v in model.state_dict().items())
