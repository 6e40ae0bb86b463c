"""ONNX export (two graphs) against PyTorch, the onnxruntime backend against the reference run,
and the opt-in int8 backend (near the fp32 boxes). Skipped with a reason without onnx/onnxruntime."""

import json

import numpy as np
import pytest
import torch

from conftest import shared_path

onnx = pytest.importorskip("onnx", reason="the 'onnx' extra (onnx, onnxruntime) is not installed")
ort = pytest.importorskip("onnxruntime", reason="the 'onnx' extra (onnx, onnxruntime) is not installed")

from hift.deploy.backends import OnnxRuntimeBackend, make_onnx_backend  # noqa: E402
from hift.deploy.onnx_export import FEATURE_NAMES, SEARCH_FEATURE_NAMES, export_onnx  # noqa: E402
from hift.io.checkpoint import load_model  # noqa: E402
from hift.tracking.tracker import HiFTTracker  # noqa: E402


@pytest.fixture(scope="module")
def model():
    return load_model(shared_path("reference", "official_layout_weights.pth"))


@pytest.fixture(scope="module")
def exported(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx")
    paths = export_onnx(model, out)
    return out, paths


def _close(got, reference, tolerance=1e-4):
    return np.all(np.abs(got - reference) <= tolerance * (1 + np.abs(reference)))


def test_export_writes_two_valid_graphs_and_leaves_the_model_in_eval_mode(model, exported):
    out, paths = exported
    assert not model.training
    template = onnx.load(str(paths["template"]))
    search = onnx.load(str(paths["search"]))
    assert [i.name for i in template.graph.input] == ["template"]
    assert [o.name for o in template.graph.output] == list(FEATURE_NAMES)
    assert [i.name for i in search.graph.input] == ["search", *FEATURE_NAMES]
    assert [o.name for o in search.graph.output] == ["cls1", "cls2", "loc", *SEARCH_FEATURE_NAMES]
    description = json.loads((out / "hift_onnx.json").read_text())
    assert description["model_config"]["modulation_layout"] == "published"


@pytest.mark.parametrize("tag", ["noise", "texture"])
def test_both_graphs_agree_with_pytorch(model, exported, tag):
    _, paths = exported
    vectors = np.load(shared_path("reference", "model_io.npz"))
    z, x = vectors[f"{tag}_z"], vectors[f"{tag}_x"]
    with torch.inference_mode():
        features = [f.numpy() for f in model.extract(torch.from_numpy(z))]
        search_levels = model.extract(torch.from_numpy(x))
        expected = model.head_forward(search_levels, [torch.from_numpy(f) for f in features])
        expected.update({name: level for name, level in zip(SEARCH_FEATURE_NAMES, search_levels)})
    template = ort.InferenceSession(str(paths["template"]), providers=["CPUExecutionProvider"])
    for name, got, reference in zip(FEATURE_NAMES, template.run(list(FEATURE_NAMES), {"template": z}), features):
        assert got.shape == reference.shape and _close(got, reference), (name, np.abs(got - reference).max())
    search = ort.InferenceSession(str(paths["search"]), providers=["CPUExecutionProvider"])
    # the search graph on the PyTorch template features, so that each graph is checked on its own
    names = ["cls1", "cls2", "loc", *SEARCH_FEATURE_NAMES]
    outputs = search.run(names, {"search": x, **dict(zip(FEATURE_NAMES, features))})
    for key, got in zip(names, outputs):
        reference = expected[key].numpy()
        assert got.shape == reference.shape and _close(got, reference), (key, np.abs(got - reference).max())


def test_onnxruntime_backend_tracks_like_the_reference(exported):
    _, paths = exported
    frames = np.load(shared_path("reference", "sequence.npz"))["frames"]
    outputs = json.loads(shared_path("reference", "tracker_outputs.json").read_text())
    tracker = HiFTTracker(backend=OnnxRuntimeBackend(paths["template"], paths["search"], threads=2))
    tracker.init(frames[0], outputs["init_box_xywh"])
    results = [tracker.update(frame) for frame in frames[1:]]
    boxes = [tuple(outputs["init_box_xywh"])] + [box for box, _ in results]
    np.testing.assert_allclose(np.array(boxes), np.array(outputs["boxes_xywh"]), atol=1e-3, rtol=0)
    for (_, got), expected in zip(results, outputs["best_scores"][1:]):
        assert abs(got - expected) <= 1e-4


def _steps_from_reference_states(tracker, frames, reference):
    """One ``update`` per frame, each from the reference run's previous box, so that every box is
    one step of the backend's arithmetic and no earlier step's error carries over."""
    boxes = []
    for index in range(1, len(frames)):
        previous = reference[index - 1]
        tracker.center, tracker.size = previous[:2] + (previous[2:] - 1) / 2, previous[2:].copy()
        boxes.append(tracker.update(frames[index])[0])
    return np.array(boxes)


def test_int8_backend_stays_near_the_fp32_boxes(model, exported, tmp_path):
    shared_path("data", "train", "sequences")
    frames = np.load(shared_path("reference", "sequence.npz"))["frames"]
    outputs = json.loads(shared_path("reference", "tracker_outputs.json").read_text())
    backend = make_onnx_backend(model, int8=True, directory=tmp_path, threads=2, calibration_frames=4)
    assert (tmp_path / "search_int8.onnx").is_file()
    graph = onnx.load(str(tmp_path / "search_int8.onnx")).graph
    assert any(node.op_type == "QuantizeLinear" for node in graph.node)
    reference = np.array(outputs["boxes_xywh"], dtype=np.float64)
    _, paths = exported
    got = {}
    for name, each in (("fp32", OnnxRuntimeBackend(paths["template"], paths["search"], threads=2)), ("int8", backend)):
        tracker = HiFTTracker(backend=each)
        tracker.init(frames[0], outputs["init_box_xywh"])
        got[name] = _steps_from_reference_states(tracker, frames, reference)
    assert np.all(np.isfinite(got["int8"]))
    # int8 is lossy, so not the 1e-3 px of the fp32 paths. Step by step from the same states, on
    # this clip (a target of about 41 x 28 px) int8 was measured 0.2-18.4 px from the fp32 centre
    # (median 1.6; the 6 of 29 frames over 10 px are frames where two cells score alike) and at
    # 0.91-1.06 x its size; a broken quantization (wrong scales, mismatched graphs) lands far off on
    # most frames, which the median catches.
    centre = lambda b: b[:, :2] + (b[:, 2:] - 1) / 2  # noqa: E731
    distance = np.linalg.norm(centre(got["int8"]) - centre(got["fp32"]), axis=1)
    assert np.median(distance) < 3 and distance.max() < 25, distance
    ratio = got["int8"][:, 2:] / got["fp32"][:, 2:]
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio


def test_hift_export_cli_writes_both_graphs(tmp_path, capsys):
    from hift.cli.main import main

    weights = shared_path("reference", "official_layout_weights.pth")
    assert main(["export", "--format", "onnx", str(tmp_path / "out"), "--weights", str(weights)]) == 0
    assert (tmp_path / "out" / "template.onnx").is_file() and (tmp_path / "out" / "search.onnx").is_file()
    assert "wrote" in capsys.readouterr().out


def _example():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "onnx_track.py"
    spec = importlib.util.spec_from_file_location("onnx_track_example", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return path, module


def test_standalone_example_runs_alone_and_computes_what_hift_does(exported, tmp_path, monkeypatch):
    # examples/onnx_track.py: onnxruntime and numpy only, pre- and post-processing written out
    import subprocess
    import sys

    from hift.tracking.crop import crop_patch

    out, _ = exported
    sequence = np.load(shared_path("reference", "sequence.npz"))
    outputs = json.loads(shared_path("reference", "tracker_outputs.json").read_text())
    np.save(tmp_path / "frames.npy", sequence["frames"])
    path, example = _example()
    init = ",".join(str(v) for v in outputs["init_box_xywh"])
    proc = subprocess.run([sys.executable, str(path), str(out), str(tmp_path / "frames.npy"), init],
                          capture_output=True, text=True, timeout=300, env={"PATH": ""}, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert len(proc.stdout.split()) == len(sequence["frames"])
    # its crop: numpy's bilinear resize, within a grey level of OpenCV's fixed-point one
    rng = np.random.default_rng(0)
    for _ in range(20):
        frame = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
        center, side = rng.uniform(-20, 140, 2), int(rng.integers(20, 200))
        got = example.crop(frame, center, 127, side, np.array([10, 20, 30], np.uint8))
        want = crop_patch(frame, center, 127, side, np.array([10, 20, 30]))
        assert np.abs(got.astype(int) - want).max() <= 1
    # the rest of it: with hift's crop, the published tracker's boxes (this random reference network
    # is sensitive enough for a grey level to flip a later frame's best cell, so the crop is swapped)
    monkeypatch.setattr(example, "crop", lambda frame, center, out_side, side, fill: crop_patch(
        frame, center, out_side, side, fill))
    tracker = example.OnnxHiFT(out)
    tracker.init(sequence["frames"][0], outputs["init_box_xywh"])
    boxes = [outputs["init_box_xywh"]] + [tracker.update(frame)[0] for frame in sequence["frames"][1:]]
    np.testing.assert_allclose(np.array(boxes), np.array(outputs["boxes_xywh"]), atol=1e-3, rtol=0)


def test_track_runs_an_exported_folder_with_its_manifest(exported, tmp_path, capsys):
    import cv2

    from hift.cli.main import main

    out, _ = exported
    frames = np.load(shared_path("reference", "sequence.npz"))["frames"][:5]
    folder = tmp_path / "frames"  # the boxes go beside the frame folder: nothing is written into an input
    folder.mkdir()
    for index, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"{index:04d}.png"), frame)
    args = ["track", str(folder), "--init", "100,80,40,30", "--weights", str(out), "--device", "cpu"]
    assert main(args + ["--backend", "onnxruntime", "--boxes", str(tmp_path / "boxes.txt")]) == 0
    assert len((tmp_path / "boxes.txt").read_text().splitlines()) == 5
    capsys.readouterr()
    assert main(args + ["--backend", "fused"]) == 2
    assert "runs with --backend onnxruntime or int8" in capsys.readouterr().err


def test_int8_keeps_a_depthwise_backbone_float32_and_quantizes_the_rest(tmp_path):
    from hift.deploy.quantize import has_int8_dot_product, keeps_backbone_float, quantization_tag
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    shared_path("data", "train", "sequences")
    assert not keeps_backbone_float(build_model(ModelConfig()))  # AlexNet: plain convolutions
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone="nanotrack_v3_mobilenet", backbone_pretrained=False, d_model=64,
                                    num_heads=2, feedforward_dim=128, head_groups=16, modulation_layout="fixed")).eval()
    assert keeps_backbone_float(model)
    assert quantization_tag(model).endswith("f" if has_int8_dot_product() else "fr")
    make_onnx_backend(model, int8=True, directory=tmp_path, threads=2, calibration_frames=4)
    graph = onnx.load(str(tmp_path / "search_int8.onnx")).graph
    dequantized = {output for node in graph.node if node.op_type == "DequantizeLinear" for output in node.output}
    convolutions = [node for node in graph.node if node.op_type == "Conv"]
    backbone = [n for n in convolutions if n.name.startswith("/backbone/")]
    head = [n for n in convolutions if n.name.startswith("/head/")]
    assert backbone and head
    assert not any(set(n.input) & dequantized for n in backbone)  # float32 weights and inputs
    assert all(n.input[1] in dequantized for n in head)  # int8 weights
