"""The fused fast path reproduces the published HiFT: network outputs (1e-4) and tracker boxes
(1e-3 px) and scores (1e-4) on ../shared/reference, as tests/test_reference_model.py does for the
eager model."""

import json

import numpy as np
import pytest
import torch
from torch import nn

from conftest import shared_path, track_reference_sequence
from hift.deploy.backends import FusedBackend, make_backend
from hift.deploy.fuse import FusedHiFT, fold_batchnorm, fold_conv_bn
from hift.errors import InputError
from hift.io.checkpoint import load_model
from hift.models.config import ModelConfig
from hift.models.hift import build_model
from hift.tracking.tracker import HiFTTracker


@pytest.fixture(scope="module")
def model():
    return load_model(shared_path("reference", "official_layout_weights.pth"))


@pytest.fixture(scope="module")
def reference_run():
    sequence = np.load(shared_path("reference", "sequence.npz"))
    outputs = json.loads(shared_path("reference", "tracker_outputs.json").read_text())
    return sequence["frames"], outputs


def _close(got, reference, tolerance=1e-4):
    return np.all(np.abs(got - reference) <= tolerance * (1 + np.abs(reference)))


def test_folded_conv_bn_equals_the_pair():
    torch.manual_seed(0)
    seq = nn.Sequential(nn.Conv2d(5, 7, 3), nn.BatchNorm2d(7), nn.ReLU())
    seq[1].running_mean.uniform_(-1, 1)
    seq[1].running_var.uniform_(0.5, 2)
    seq[1].weight.data.uniform_(-2, 2)  # negative scales too
    seq.eval()
    x = torch.randn(2, 5, 9, 9)
    with torch.no_grad():
        expected = seq(x)
        weight, bias = fold_conv_bn(seq[0], seq[1])
        assert torch.allclose(torch.relu(nn.functional.conv2d(x, weight, bias)), expected, atol=1e-5)
        folded = fold_batchnorm(seq)
        assert isinstance(folded[1], nn.Identity)
        assert torch.allclose(folded(x), expected, atol=1e-5)


@pytest.mark.parametrize("tag", ["noise", "texture"])
def test_fused_network_outputs_match_reference(model, tag):
    vectors = np.load(shared_path("reference", "model_io.npz"))
    fused = FusedHiFT(model)
    with torch.inference_mode():
        fused.set_template_features(fused.extract(torch.from_numpy(vectors[f"{tag}_z"]), template=True))
        outputs = fused.head_forward(fused.extract(torch.from_numpy(vectors[f"{tag}_x"])))
    for key in ("cls1", "cls2", "loc"):
        reference = vectors[f"{tag}_{key}"]
        got = outputs[key].numpy()
        assert got.shape == reference.shape
        assert _close(got, reference), (key, np.abs(got - reference).max())




def test_fused_tracker_reproduces_reference_boxes_and_scores(model, reference_run):
    frames, outputs = reference_run
    boxes, scores = track_reference_sequence(HiFTTracker(backend=FusedBackend(model)), frames, outputs)
    np.testing.assert_allclose(np.array(boxes), np.array(outputs["boxes_xywh"]), atol=1e-3, rtol=0)
    for got, expected in zip(scores[1:], outputs["best_scores"][1:]):
        assert abs(got - expected) <= 1e-4


def test_fused_without_nnpack_tracks_like_the_reference(model, reference_run):
    # The oneDNN-only path (machines without NNPACK): the first 6 frames, to keep the suite short.
    frames, outputs = reference_run
    backend = FusedBackend(model)
    backend.network = FusedHiFT(model, use_nnpack=False)
    assert not backend.network.use_nnpack
    boxes, scores = track_reference_sequence(HiFTTracker(backend=backend), frames[:6], outputs)
    np.testing.assert_allclose(np.array(boxes), np.array(outputs["boxes_xywh"][:6]), atol=1e-3, rtol=0)
    for got, expected in zip(scores[1:], outputs["best_scores"][1:6]):
        assert abs(got - expected) <= 1e-4


def test_fused_backend_returns_float32_numpy_of_the_protocol_shapes(model, reference_run):
    frames, outputs = reference_run
    backend = make_backend("fused", model, "cpu")
    patch = np.ascontiguousarray(frames[0][:127, :127])
    backend.set_template(patch)
    cls1, cls2, loc = backend.predict(np.ascontiguousarray(np.resize(frames[1], (287, 287, 3))))
    assert (cls1.shape, cls2.shape, loc.shape) == ((2, 11, 11), (1, 11, 11), (4, 11, 11))
    assert cls1.dtype == cls2.dtype == loc.dtype == np.float32


def test_fused_fixed_layout_matches_eager_model():
    # The "fixed" modulation layout (new training runs) takes the other branch of the reshape.
    torch.manual_seed(1)
    model = build_model(ModelConfig(modulation_layout="fixed")).eval()
    for layer in model.transformer.encoder_layers:
        layer.modulation.gamma.data.fill_(0.7)  # make the modulation layer matter
    _assert_fused_matches_eager(model, FusedHiFT(model))


def _assert_fused_matches_eager(model, fused):
    template, search = torch.rand(1, 3, 127, 127) * 255, torch.rand(1, 3, 287, 287) * 255
    with torch.inference_mode():
        expected = model(template, search)
        fused.set_template_features(fused.extract(template, template=True))
        got = fused.head_forward(fused.extract(search))
    for key in ("cls1", "cls2", "loc"):
        assert _close(got[key].numpy(), expected[key].numpy()), key


def test_unknown_backend_is_an_input_error_and_unsupported_variants_run_eagerly():
    from hift.tracking.tracker import TorchBackend

    with pytest.raises(InputError, match="unknown backend"):
        make_backend("tensorrt", build_model(), "cpu")
    with pytest.warns(UserWarning, match="eager"):
        backend = make_backend("fused", build_model(ModelConfig(variant="baseline")), "cpu")
    assert isinstance(backend, TorchBackend)


def test_fused_generic_backbone_efficientnet_matches_eager():
    # Backbones without a hand-written path get BatchNorm folded generically (checked at build).
    torch.manual_seed(2)
    model = build_model(ModelConfig(backbone="efficientnet_lite0")).eval()
    for module in model.modules():
        if isinstance(module, nn.BatchNorm2d):  # non-trivial statistics, so that folding matters
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
    fused = FusedHiFT(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fused.generic_backbone.modules())
    _assert_fused_matches_eager(model, fused)
