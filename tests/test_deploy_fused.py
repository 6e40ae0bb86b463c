"""The fused fast path is the models/ network itself, prepared for speed: it reproduces the
published HiFT (network outputs 1e-4, tracker boxes within 5e-4 px, scores 1e-4 on
../shared/reference) and runs any network models/ builds, every backbone and variant, with the
same outputs as eager PyTorch."""

import copy
import json
import typing

import numpy as np
import pytest
import torch
from torch import nn

from conftest import shared_path, track_reference_sequence
from hift.deploy.backends import EagerBackend, FusedBackend
from hift.deploy.registry import make_backend
from hift.deploy.fuse import (StridedMaxPool2d, TunedConv, choose_algorithm, fold_batchnorm,
                              fold_conv_bn, inference_copy, strided_max_pool, tune_convolutions)
from hift.errors import InputError
from hift.models.config import ModelConfig
from hift.models.hift import build_model
from hift.tracking.tracker import HiFTTracker

BACKBONES = typing.get_args(typing.get_type_hints(ModelConfig)["backbone"])
VARIANTS = typing.get_args(typing.get_type_hints(ModelConfig)["variant"])


pytestmark = pytest.mark.usefixtures("module_cache")  # one cache for the file: each layer is measured once here


@pytest.fixture(scope="module")
def model(published_model):
    return published_model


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


def test_strided_max_pool_is_max_pool():
    x = torch.randn(1, 4, 29, 30)
    for kernel, stride in ((3, 2), (2, 2), (3, 1)):
        assert torch.equal(strided_max_pool(x, kernel, stride), nn.functional.max_pool2d(x, kernel, stride))


def _reference_outputs_of(fast, vectors, tag):
    with torch.inference_mode():
        template = fast.extract(torch.from_numpy(vectors[f"{tag}_z"]))
        search = torch.from_numpy(vectors[f"{tag}_x"])
        tune_convolutions(fast, search, template)
        return fast.head_forward(fast.extract(search), template)


@pytest.mark.parametrize("tag", ["noise", "texture"])
def test_fused_network_outputs_match_reference(model, tag):
    vectors = np.load(shared_path("reference", "model_io.npz"))
    fast = inference_copy(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())
    assert any(isinstance(m, StridedMaxPool2d) for m in fast.modules())
    outputs = _reference_outputs_of(fast, vectors, tag)
    for key in ("cls1", "cls2", "loc"):
        reference = vectors[f"{tag}_{key}"]
        got = outputs[key].numpy()
        assert got.shape == reference.shape
        assert _close(got, reference), (key, np.abs(got - reference).max())


def _reference_distance(boxes, scores, outputs):
    """(largest box distance in px, largest score error) of a tracked run from the published one."""
    distance = float(np.abs(np.array(boxes) - np.array(outputs["boxes_xywh"][:len(boxes)])).max())
    score_error = max(abs(got - expected) for got, expected in zip(scores[1:], outputs["best_scores"][1:]))
    return distance, score_error


@pytest.fixture(scope="module")
def tracked(model, reference_run):
    """``tracked(name)``: (boxes, scores) of backend ``name`` (``fused_direct``: fused on direct
    kernels) over the reference sequence, tracked once for the module's tests."""
    runs = {}

    def run(name):
        if name not in runs:
            backend = FusedBackend(model, tune=False) if name == "fused_direct" else make_backend(name, model, "cpu")
            runs[name] = track_reference_sequence(HiFTTracker(backend=backend), *reference_run)
        return runs[name]

    return run


@pytest.mark.parametrize("name, bound", [("eager", 1e-3), ("fused", 1e-3), ("fused_direct", 5e-4)])
def test_backends_reproduce_reference_boxes_and_scores(reference_run, tracked, name, bound):
    _, outputs = reference_run
    distance, score_error = _reference_distance(*tracked(name), outputs)
    print(f"{name}: boxes within {distance:.2e} px of the reference, scores within {score_error:.1e}")
    assert distance <= bound and score_error <= 1e-4


class _Float64Backend(EagerBackend):
    """The network in float64: the arithmetic every float32 backend rounds (its outputs and
    template features are handed over as float32, a rounding of 6e-8 relative)."""

    def __init__(self, model):
        super().__init__(copy.deepcopy(model).double())

    def _tensor(self, patch):
        return super()._tensor(patch).double()

    def set_template(self, features):
        self.template_features = [torch.as_tensor(np.asarray(level, dtype=np.float64)) for level in features]


@pytest.fixture(scope="module")
def float64_boxes(model, reference_run):
    frames, outputs = reference_run
    boxes, _ = track_reference_sequence(HiFTTracker(backend=_Float64Backend(model)), frames, outputs)
    return np.array(boxes)


@pytest.mark.parametrize("name", ["eager", "fused", "fused_direct"])
def test_backends_track_within_5e_4_px_of_the_network_in_float64(tracked, float64_boxes, name):
    # Against the exact arithmetic rather than the published float32 boxes, which carry their own
    # CPU's rounding (2.3e-4 px from float64 here): a float32 path that rounds otherwise (the tuned
    # algorithms, another CPU's kernels) adds its own walk to that one, but not to this.
    boxes, _ = tracked(name)
    distance = float(np.abs(np.array(boxes) - float64_boxes).max())
    print(f"{name}: boxes within {distance:.2e} px of the network in float64")
    assert distance <= 5e-4


def test_the_measured_choice_is_cached_per_machine_and_reused(model, reference_run, tmp_path, monkeypatch):
    monkeypatch.setenv("HIFT_CACHE_DIR", str(tmp_path / "cache"))
    frames, outputs = reference_run
    backend = FusedBackend(model)
    track_reference_sequence(HiFTTracker(backend=backend), frames[:2], outputs)
    assert any("measured" in entry for entry in backend.conv_algorithms)
    cached = json.loads((tmp_path / "cache" / "conv_algorithms.json").read_text())
    (machine, choices), = cached.items()
    assert "torch" in machine and len(choices) >= 5
    again = FusedBackend(model)
    track_reference_sequence(HiFTTracker(backend=again), frames[:2], outputs)
    assert [e["algorithm"] for e in again.conv_algorithms] == [e["algorithm"] for e in backend.conv_algorithms]
    assert not any("measured" in entry for entry in again.conv_algorithms)  # read, not measured again


def test_an_inaccurate_or_slower_algorithm_is_not_chosen():
    assert choose_algorithm({"direct": {"seconds": 1.0, "error_ratio": 1.0},
                             "nnpack": {"seconds": 0.5, "error_ratio": 50.0}}) == "direct"
    assert choose_algorithm({"direct": {"seconds": 1.0, "error_ratio": 1.0},
                             "nnpack": {"seconds": 0.98, "error_ratio": 2.0}}) == "direct"
    assert choose_algorithm({"direct": {"seconds": 1.0, "error_ratio": 1.0},
                             "nnpack": {"seconds": 0.5, "error_ratio": 2.0}}) == "nnpack"


def _random_network_and_crops(seed: int):
    """(the published architecture with seeded random weights and BatchNorm statistics, a search
    crop, the template features): a 207 search crop, smaller than the tracker's (11x11 correlation
    maps, 6x6 head), has the same layers and tunes faster."""
    torch.manual_seed(seed)
    source = _randomise_batchnorm(build_model(ModelConfig()))
    rng = torch.Generator().manual_seed(0)
    search = (torch.rand(1, 3, 207, 207, generator=rng) * 255).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        template = source.extract(torch.rand(1, 3, 127, 127, generator=rng) * 255)
    return source, search, template


def test_choices_that_move_the_network_output_are_undone(monkeypatch):
    # each layer's choice passes alone (reported as accurate), but the chosen algorithm adds 0.1%
    # noise: the step's check against float64 must fall back until the step is accurate again
    from hift.deploy import conv_algorithms, fuse, tuning

    source, search, template = _random_network_and_crops(4)
    real = fuse.run_convolution

    def noisy(conv, x, algorithm, weight, bias):
        out = real(conv, x, algorithm, weight, bias)
        if algorithm != "winograd_2x2_3x3":
            return out
        noise = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
        return out + 1e-3 * float(out.abs().max()) * noise

    def tuned_step(fast):
        with torch.inference_mode():
            return fast.head_forward(fast.extract(search), template)

    monkeypatch.setattr(tuning, "measure_algorithms", lambda conv, shape, candidates, channels_last: {
        name: {"seconds": 0.5 if name == "winograd_2x2_3x3" else 1.0, "error_ratio": 1.0}
        for name in candidates if name in ("direct", "winograd_2x2_3x3")})
    monkeypatch.setattr(tuning, "choose_in_place", lambda layers, step: None)
    # unskewed, Winograd's own rounding is within the budget: the choice is kept
    fast = inference_copy(source)
    kept = tune_convolutions(fast, search, template, use_cache=False)
    assert any(entry["algorithm"] == "winograd_2x2_3x3" for entry in kept)
    assert not any("reverted_from" in entry for entry in kept)
    accurate = tuned_step(fast)

    monkeypatch.setattr(conv_algorithms, "run_convolution", noisy)
    fast = inference_copy(source)
    report = tune_convolutions(fast, search, template, use_cache=False)
    undone = [entry for entry in report if entry.get("reverted_from") == "winograd_2x2_3x3"]
    assert undone and all(entry["algorithm"] == "direct" for entry in undone)
    error = report[0]["network_error"]
    assert error["tuned"] <= max(fuse.NETWORK_ERROR_RATIO * error["direct_nchw"], fuse.NETWORK_ERROR_FLOOR)
    budget = max(fuse.NETWORK_ERROR_RATIO * error["direct_nchw"], fuse.NETWORK_ERROR_FLOOR)
    assert fuse.output_error(tuned_step(fast), accurate) <= 2 * budget
    # the layer-by-layer choice alone, before the check, is what it mended
    names = {entry["layer"] for entry in undone}
    for name, module in fast.named_modules():
        if name in names:
            module.algorithms = {size: "winograd_2x2_3x3" for size in module.algorithms}
    assert fuse.output_error(tuned_step(fast), accurate) > 2 * budget


def test_the_head_runs_as_a_trace_with_the_module_outputs(model, reference_run):
    from hift.deploy import fuse

    frames, outputs = reference_run
    backend = FusedBackend(model)
    boxes, _ = track_reference_sequence(HiFTTracker(backend=backend), frames[:3], outputs)
    assert len(backend._traced_heads) == 1  # one trace (or its refusal) per search-feature shape
    rng = np.random.default_rng(1)
    search = rng.integers(0, 256, (287, 287, 3), dtype=np.uint8)
    with torch.inference_mode():
        features = [torch.from_numpy(level) for level in backend.features(search)]
    # which algorithms timing chose for the head decides whether its trace matches to 1e-6 (a
    # Winograd head once differed by 1.2e-6 and was refused; on a busy machine a one-thread kernel
    # can win for a down-sampling layer): on the direct kernels every convolution outside the
    # backbone must trace
    from hift.deploy.head_trace import _head_convolutions
    for _, conv in _head_convolutions(backend.model):
        conv.algorithms = {size: "direct" for size in conv.algorithms}
    traced = fuse.trace_head(backend.model, features, backend.template_features)
    assert traced is not None  # the published head traces
    with torch.inference_mode():
        got = traced(*features, *backend.template_features)
        want = backend.model.head_forward(features, backend.template_features)
    assert fuse.output_error(got, (want["cls1"], want["cls2"], want["loc"])) <= fuse.TRACE_TOLERANCE
    # a backbone convolution on a one-thread algorithm runs outside the trace: it still traces
    first = backend.model.backbone.layer1[0]
    first.algorithms = {size: "direct_1thread" for size in first.algorithms}
    assert first.algorithms and fuse.trace_head(backend.model, features, backend.template_features) is not None
    # a head convolution on a one-thread algorithm: the trace would drop the thread switch
    conv = backend.model.head.cls1_output
    conv.algorithms = {size: "direct_1thread" for size in conv.algorithms} or {(11, 11): "direct_1thread"}
    assert fuse.trace_head(backend.model, features, backend.template_features) is None


def test_fused_backend_returns_float32_numpy_of_the_protocol_shapes(model, reference_run):
    frames, outputs = reference_run
    backend = make_backend("fused", model, "cpu")
    assert backend.offers_template_update and backend.offers_search_features
    backend.set_template(backend.template(np.ascontiguousarray(frames[0][:127, :127])))
    cls1, cls2, loc, _ = backend.predict(np.ascontiguousarray(np.resize(frames[1], (287, 287, 3))))
    assert (cls1.shape, cls2.shape, loc.shape) == ((2, 11, 11), (1, 11, 11), (4, 11, 11))
    assert cls1.dtype == cls2.dtype == loc.dtype == np.float32


def _randomise_batchnorm(model):
    for module in model.modules():
        if isinstance(module, nn.BatchNorm2d):  # non-trivial statistics, so that folding matters
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
    for layer in getattr(model.transformer, "encoder_layers", []):
        if getattr(layer, "modulation", None) is not None:
            layer.modulation.gamma.data.fill_(0.7)  # make the modulation layer matter
    return model.eval()


def _assert_fused_matches_eager(model):
    rng = np.random.default_rng(0)
    template = rng.integers(0, 256, (127, 127, 3), dtype=np.uint8)
    search = rng.integers(0, 256, (287, 287, 3), dtype=np.uint8)
    expected, fused = EagerBackend(model), FusedBackend(model)
    for backend in (expected, fused):
        backend.set_template(backend.template(template))
    *want, want_features = expected.predict(search, with_features=True)
    *got, got_features = fused.predict(search, with_features=True)
    for a, b in zip(got, want):
        assert _close(a, b, 1e-3), np.abs(a - b).max()
    for a, b in ((torch.from_numpy(a), torch.from_numpy(b)) for a, b in zip(got_features, want_features)):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-3 * float(b.abs().max()))
    return fused


@pytest.mark.parametrize("backbone", BACKBONES)
def test_every_backbone_runs_fused_like_eager(backbone):
    # no code of its own in deploy/: the network that models/ builds, folded and tuned
    torch.manual_seed(2)
    model = _randomise_batchnorm(build_model(ModelConfig(backbone=backbone, modulation_layout="fixed")))
    fused = _assert_fused_matches_eager(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fused.model.modules())
    assert any(isinstance(m, TunedConv) for m in fused.model.backbone.modules())


@pytest.mark.parametrize("variant", [v for v in VARIANTS if v != "hift"])
def test_every_variant_runs_fused_like_eager(variant):
    torch.manual_seed(3)
    _assert_fused_matches_eager(_randomise_batchnorm(build_model(ModelConfig(variant=variant))))


def test_unknown_backend_is_an_input_error():
    with pytest.raises(InputError, match="unknown backend"):
        make_backend("tvm", build_model(), "cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none here)")
def test_fused_on_cuda_matches_eager_on_cpu(model, reference_run):
    frames, outputs = reference_run
    tracked_run = track_reference_sequence(HiFTTracker(backend=make_backend("fused", model, "cuda")), frames, outputs)
    distance, score_error = _reference_distance(*tracked_run, outputs)
    print(f"fused on cuda: boxes within {distance:.2e} px of the reference")
    assert distance <= 1e-3 and score_error <= 1e-4


@pytest.mark.parametrize("kernel, stride, side", [(11, 2, 31), (4, 2, 17), (3, 1, 12), (5, 1, 15)])
def test_every_algorithm_computes_the_convolution(kernel, stride, side):
    from hift.deploy.fuse import applicable_algorithms, nnpack_usable, run_convolution

    torch.manual_seed(4)
    conv = nn.Conv2d(6, 5, kernel, stride=stride).eval()
    x = torch.randn(1, 6, side, side)
    with torch.inference_mode():
        expected = conv(x)
        for algorithm in applicable_algorithms(conv, x.shape, nnpack_usable()):
            got = run_convolution(conv, x, algorithm, conv.weight, conv.bias)
            assert got.shape == expected.shape and torch.allclose(got, expected, atol=1e-4), algorithm


def test_a_second_run_reuses_the_cached_start_up(tmp_path, monkeypatch):
    # what the first run measured, checked in float64 and traced is read back by the next one:
    # nothing is measured, checked or traced again, and the same choices and head outputs result
    from hift.deploy import fuse, head_trace, tuning

    monkeypatch.setenv("HIFT_CACHE_DIR", str(tmp_path / "cache"))
    source, search, template = _random_network_and_crops(5)

    def prepare(notices):
        fast = fuse.inference_copy(source)
        report = fuse.tune_convolutions(fast, search, template, notice=notices.append)
        with torch.inference_mode():
            features = fast.extract(search)
        return fast, report, features, fuse.cached_trace_head(fast, features, template, notice=notices.append)

    first_notices, second_notices = [], []
    fast, first, features, traced = prepare(first_notices)
    assert "checking the tuned network against float64" in first_notices and traced is not None
    assert "tracing the head" in first_notices

    def refuse(*args, **kwargs):
        raise AssertionError("measured again")

    for module, name in ((tuning, "measure_algorithms"), (tuning, "keep_network_accuracy"), (tuning, "choose_in_place"),
                         (head_trace, "trace_head")):
        monkeypatch.setattr(module, name, refuse)
    fast_again, second, features_again, loaded = prepare(second_notices)
    assert second_notices == [] and loaded is not None
    assert [e["algorithm"] for e in second] == [e["algorithm"] for e in first]
    assert second[0]["network_error"]["cached"] is True
    with torch.inference_mode():
        error = fuse.output_error(loaded(*features_again, *template), traced(*features, *template))
    assert error <= fuse.TRACE_TOLERANCE
    # other weights: another model fingerprint, so the network is checked again
    monkeypatch.setattr(tuning, "keep_network_accuracy", lambda *args: checked.append(True))
    checked = []
    with torch.no_grad():
        source.head.cls1_output.bias.add_(0.01)
    fuse.tune_convolutions(fuse.inference_copy(source), search, template, notice=lambda what: None)
    assert checked == [True]
