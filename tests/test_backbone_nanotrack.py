"""NanoTrack v3's MobileNetV3 trunk as a HiFT backbone, and NanoTrack v3's own network.

The weights come from ../shared/peers/nanotrack_v3 (skipped with a reason when absent); the
network definitions are checked against the authors' ONNX export of the same weights.
"""

import numpy as np
import pytest
import torch

from conftest import shared_path
from hift.errors import CheckpointError, InputError
from hift.models.backbones.mobilenetv3 import (LEVEL_BLOCKS, MobileNetV3Trunk, NanoTrackV3MobileNet, load_trunk,
                                              read_nanotrack_v3_state)
from hift.models.config import ModelConfig
from hift.models.hift import HiFT
from hift.models.nanotrack import nanotrack_v3_from_state, on_hift_grid, output_positions


@pytest.fixture(scope="module")
def v3_dir():
    return shared_path("peers", "nanotrack_v3")


@pytest.fixture(scope="module")
def v3_state(v3_dir):
    return read_nanotrack_v3_state(v3_dir / "nanotrackv3_state_dict.pt")


def test_trunk_loads_strictly_and_matches_the_authors_onnx(v3_dir, v3_state):
    ort = pytest.importorskip("onnxruntime")
    trunk = MobileNetV3Trunk()
    load_trunk(trunk, v3_state, where="v3")
    trunk.eval()
    image = np.random.default_rng(0).uniform(0, 255, (1, 3, 255, 255)).astype(np.float32)
    expected = ort.InferenceSession(str(v3_dir / "nanotrack_backbone.onnx")).run(None, {"input": image})[0]
    with torch.no_grad():
        low = trunk(torch.from_numpy(image))[-1].numpy()
    assert low.shape == expected.shape == (1, 96, 16, 16)
    np.testing.assert_allclose(low, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())


def test_trunk_refuses_a_file_of_another_layout(v3_state):
    damaged = {k: v for k, v in v3_state.items() if k != "backbone.features.4.conv.5.fc.0.weight"}
    with pytest.raises(CheckpointError, match="features.4.conv.5.fc.0.weight"):
        load_trunk(MobileNetV3Trunk(), damaged)
    reshaped = dict(v3_state)
    reshaped["backbone.features.9.conv.7.weight"] = torch.zeros(64, 288, 1, 1)
    with pytest.raises(CheckpointError, match="shape"):
        load_trunk(MobileNetV3Trunk(), reshaped)
    extra = {**v3_state, "backbone.features.10.conv.0.weight": torch.zeros(1)}
    with pytest.raises(CheckpointError, match="unexpected"):
        load_trunk(MobileNetV3Trunk(), extra)


def test_missing_weights_file_is_a_clear_error(tmp_path, monkeypatch):
    with pytest.raises(InputError, match="not found"):
        read_nanotrack_v3_state(tmp_path / "absent.pt")
    monkeypatch.setenv("HIFT_NANOTRACK_V3_DIR", str(tmp_path))
    with pytest.raises(InputError, match="nanotrackv3_state_dict.pt"):
        HiFT(ModelConfig(backbone="nanotrack_v3_mobilenet", backbone_pretrained=True))


def test_three_levels_at_stride_16_give_the_11x11_grid(v3_dir):
    backbone = NanoTrackV3MobileNet(pretrained=True, weights=v3_dir / "nanotrackv3_state_dict.pt").eval()
    assert backbone.stride == 16 and LEVEL_BLOCKS == (6, 8, 9)
    with torch.no_grad():
        trunk_levels = backbone.trunk(torch.zeros(1, 3, 287, 287))
        template = backbone(torch.zeros(1, 3, 127, 127))
        search = backbone(torch.zeros(1, 3, 287, 287))
    assert [tuple(level.shape[1:]) for level in trunk_levels] == [(40, 18, 18), (48, 18, 18), (96, 18, 18)]
    assert all(tuple(level.shape[-2:]) == (8, 8) for level in template)
    assert all(tuple(level.shape[-2:]) == (18, 18) for level in search)
    model = HiFT(ModelConfig(backbone="nanotrack_v3_mobilenet", d_model=96, num_heads=4, feedforward_dim=256,
                             head_groups=16, modulation_layout="fixed")).eval()
    with torch.no_grad():
        outputs = model(torch.zeros(2, 3, 127, 127), torch.zeros(2, 3, 287, 287))
    assert {k: tuple(v.shape) for k, v in outputs.items()} == {
        "cls1": (2, 2, 11, 11), "cls2": (2, 1, 11, 11), "loc": (2, 4, 11, 11)}


def test_search_cells_follow_the_target_by_16_pixels(v3_dir):
    """A feature blob moves one cell for a 16-pixel shift of the crop content (cell u at 16 u)."""
    backbone = NanoTrackV3MobileNet(pretrained=True, weights=v3_dir / "nanotrackv3_state_dict.pt").eval()
    peaks = []
    for shift in (0, 16, 32):
        image = torch.full((1, 3, 287, 287), 100.0)
        image[..., 100 + shift:124 + shift, 100:124] = 250.0
        with torch.no_grad():
            energy = backbone.trunk(image)[0].abs().sum(1)[0] - backbone.trunk(torch.full_like(image, 100.0))[0].abs().sum(1)[0]
        peaks.append(np.unravel_index(int(energy.abs().argmax()), energy.shape))
    assert [p[0] - peaks[0][0] for p in peaks] == [0, 1, 2]


def test_nanotrack_v3_network_matches_the_authors_onnx_head(v3_dir, v3_state):
    ort = pytest.importorskip("onnxruntime")
    net = nanotrack_v3_from_state(v3_state, where="v3")
    rng = np.random.default_rng(1)
    search = rng.uniform(0, 255, (1, 3, 255, 255)).astype(np.float32)
    template = rng.uniform(0, 255, (1, 3, 127, 127)).astype(np.float32)
    with torch.no_grad():
        search_features = net.features(torch.from_numpy(search))
        template_features = net.features(torch.from_numpy(template))
        logits, distances = net.head(template_features, search_features)
    # the file's neck is untrained (initial BatchNorm statistics) and not part of the network's path
    assert torch.equal(v3_state["neck.downsample.1.running_var"], torch.ones(96))
    assert int(v3_state["neck.downsample.1.num_batches_tracked"]) == 0
    expected_trunk = ort.InferenceSession(str(v3_dir / "nanotrack_backbone.onnx")).run(None, {"input": search})[0]
    np.testing.assert_allclose(search_features.numpy(), expected_trunk, rtol=1e-4, atol=1e-4 * np.abs(expected_trunk).max())
    head = ort.InferenceSession(str(v3_dir / "nanotrack_head.onnx"))
    expected_logits, expected_distances = head.run(None, {"input1": template_features.numpy(),
                                                          "input2": search_features.numpy()})
    assert logits.shape == (1, 2, 15, 15)
    np.testing.assert_allclose(logits.numpy(), expected_logits, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(distances.numpy(), expected_distances, rtol=1e-4, atol=1e-3)
    # on a 287 crop: 17 x 17 cells at 16 j + 15, of which 3..13 are HiFT's grid at 16 i + 63
    with torch.no_grad():
        grid = on_hift_grid(*net(torch.from_numpy(template), torch.zeros(1, 3, 287, 287)))
    assert grid["score"].shape == (1, 1, 11, 11) and grid["distances"].shape == (1, 4, 11, 11)
    assert output_positions(17)[3] == 63 and output_positions(17)[13] == 16 * 10 + 63


def test_distillation_terms_are_zero_only_for_the_teachers_own_maps():
    from hift.models.grid import cell_positions, encode_distances
    from hift.training.distill import distillation_terms

    score = torch.zeros(1, 1, 11, 11)
    score[0, 0, 5, 5] = 0.9
    distances = torch.full((1, 4, 11, 11), 30.0)
    positions = torch.as_tensor(cell_positions(11), dtype=torch.float32)
    from hift.models.grid import distances_to_boxes

    targets = {"score": score, "boxes": distances_to_boxes(distances, positions)}
    logit = torch.log(score / (1 - score)).clamp(-30, 30)
    exact = {"cls1": torch.cat([torch.zeros_like(logit), logit], 1), "cls2": logit, "loc": encode_distances(distances)}
    terms = distillation_terms(exact, targets)
    assert terms["distill_box"] < 1e-5
    wrong = dict(exact, loc=encode_distances(distances * 2))
    assert distillation_terms(wrong, targets)["distill_box"] > 0.5
    flipped = dict(exact, cls1=-exact["cls1"], cls2=-logit)
    assert distillation_terms(flipped, targets)["distill_score"] > terms["distill_score"] + 1


def test_the_label_gate_keeps_the_teachers_score_only_inside_the_target_box():
    from hift.training.distill import gate_by_label

    score = torch.rand(3, 1, 11, 11) * 0.9 + 0.05
    corners = torch.tensor([[100.0, 100.0, 150.0, 130.0], [0.0, 0.0, 286.0, 286.0], [100.0, 100.0, 150.0, 130.0]])
    gated = gate_by_label(score, corners, torch.tensor([0.0, 0.0, 1.0]))
    # cells at 16 j + 63: x in 100..150 -> columns 3, 4, 5; y in 100..130 -> rows 3, 4
    inside = torch.zeros(11, 11, dtype=torch.bool)
    inside[3:5, 3:6] = True
    assert torch.equal(gated[0, 0][inside], score[0, 0][inside]) and not gated[0, 0][~inside].any()
    assert torch.equal(gated[1], score[1])  # a box over the whole crop keeps every cell
    assert not gated[2].any()  # a negative pair: the teacher's score is wrong everywhere


def test_one_training_step_with_the_teacher(tmp_path, v3_dir, one_torch_thread):
    from hift.training.config import load_train_config
    from hift.training.loop import Trainer

    root = shared_path("data", "train", "sequences")
    config = load_train_config("hift_nanotrack_v3", [
        f"out_dir={tmp_path}", "batch_size=2", "data.samples_per_epoch=2", "epochs=1", "num_workers=0",
        f"model.backbone_weights={v3_dir / 'nanotrackv3_state_dict.pt'}",
        f"distillation.teacher_weights={v3_dir / 'nanotrackv3_state_dict.pt'}",
        "data.sources=[{kind: sequences, name: s, root: " + str(root) + ", frame_range: 10, num_use: 2}]",
        "checkpoint.every_steps=0", "checkpoint.keep_epochs=false", "log.progress=false"])
    trainer = Trainer(config)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.train(max_steps=1)
    row = trainer.history[0]
    assert all(np.isfinite(row[k]) for k in ("total", "cls1", "cls2", "iou", "distill_score", "distill_box"))
    assert row["total"] > row["distill_score"] + row["distill_box"]
    after = trainer.model.state_dict()
    assert torch.equal(after["backbone.trunk.features.9.conv.7.weight"], before["backbone.trunk.features.9.conv.7.weight"])
    assert not torch.equal(after["backbone.adjust.2.0.weight"], before["backbone.adjust.2.0.weight"])
    for key in ("downsample_low.0.weight", "head.box_output.weight"):  # the head learns
        assert not torch.equal(after[key], before[key]), key


def test_checkpoints_of_earlier_versions_load_whatever_head_channels_said():
    """Earlier versions wrote ``head_channels: 192`` (never read) beside any d_model."""
    from hift.io.checkpoint import stored_model_config

    stored = {"architecture": "hift", "backbone": "nanotrack_v3_mobilenet", "d_model": 128, "num_heads": 4,
              "head_channels": 192}
    config = ModelConfig(**stored_model_config(stored, "old.pt"))
    assert config.d_model == 128 and config.backbone == "nanotrack_v3_mobilenet"
