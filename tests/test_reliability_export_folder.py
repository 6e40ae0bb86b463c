"""``hift export`` replaces an export folder whole: a re-export leaves no file of the earlier one
(an int8 search graph, OpenVINO IR), an export that fails or is interrupted leaves the earlier
folder byte for byte and no staging folder, bad calibration data is refused before any work, a
folder hift did not write is never replaced; ``--format checkpoint --half`` keeps what float16
cannot hold in float32 and the file loads; a checkpoint OUT naming a folder is one line."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from test_reliability_eval import cli, one_line_error

pytest.importorskip("onnx", reason="the 'onnx' extra (onnx, onnxruntime) is not installed")


def _small_model(seed: int):
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    torch.manual_seed(seed)
    return build_model(ModelConfig(backbone="nanotrack_v3_mobilenet", backbone_pretrained=False, d_model=64,
                                   num_heads=2, feedforward_dim=128, head_groups=16,
                                   modulation_layout="fixed")).eval()


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """Two small checkpoints of one architecture, other weights: {"a": path, "b": path}."""
    from hift.io.checkpoint import save_checkpoint

    folder = tmp_path_factory.mktemp("weights")
    return {name: save_checkpoint(folder / f"{name}.pt", _small_model(seed)) for seed, name in enumerate("ab")}


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    """A data root with one short sequence (train/sequences/<name>/img + groundtruth.txt)."""
    import cv2

    root = tmp_path_factory.mktemp("calibration")
    sequence = root / "train" / "sequences" / "seq"
    (sequence / "img").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for index in range(3):
        cv2.imwrite(str(sequence / "img" / f"{index:04d}.jpg"), rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))
    (sequence / "groundtruth.txt").write_text("100,80,60,50\n104,82,60,50\n108,84,60,50\n")
    return root


def _export(capsys, out, weights, *extra):
    return cli(capsys, "export", "--format", "onnx", out, "--weights", weights, "--quiet", *extra)


def _contents(folder):
    """{name: bytes} of every file in ``folder``."""
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir())}


def _leftovers(parent, out):
    """Entries beside ``out`` that a staged export would leave (its staging or set-aside folder)."""
    return [path.name for path in parent.iterdir() if path.name.startswith(f".{out.name}.")]


def test_a_reexport_removes_the_earlier_int8_graph_and_ir(weights, calibration, tmp_path, capsys):
    import cv2

    out = tmp_path / "exported"
    code, _, lines = _export(capsys, out, weights["a"], "--int8", "--calibration-data", calibration,
                             "--calibration-frames", "2")
    assert code == 0, lines
    assert (out / "search_int8.onnx").is_file()
    for name in ("template.xml", "template.bin", "search.xml", "search.bin"):  # as --format openvino leaves them
        (out / name).write_bytes(b"earlier IR")
    code, stdout, lines = _export(capsys, out, weights["b"])
    assert code == 0, lines
    assert sorted(path.name for path in out.iterdir()) == ["hift_onnx.json", "search.onnx", "template.onnx"]
    assert f"{out / 'hift_onnx.json'}" in stdout
    assert _leftovers(tmp_path, out) == []
    # the int8 backend finds no int8 graph instead of pairing a's with b's template graph
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0000.png"), np.zeros((120, 160, 3), np.uint8))
    code, _, lines = cli(capsys, "track", frames, "--init", "50,40,30,20", "--weights", out, "--backend", "int8",
                         "--device", "cpu", "--quiet", "--boxes", tmp_path / "boxes.txt")
    assert code == 2
    one_line_error(lines, out / "search_int8.onnx", "not found")


@pytest.mark.parametrize("failure", [KeyboardInterrupt, RuntimeError])
def test_an_export_that_stops_after_the_first_graph_leaves_the_earlier_folder_whole(weights, tmp_path, capsys,
                                                                                    monkeypatch, failure):
    import hift.deploy.onnx_export as onnx_export

    out = tmp_path / "exported"
    assert _export(capsys, out, weights["a"])[0] == 0
    before = _contents(out)
    real_export, calls = onnx_export._export, []

    def stops_at_the_second_graph(*args, **kwargs):
        calls.append(args[2])
        if len(calls) == 2:
            raise failure("stopped between the two graphs")
        return real_export(*args, **kwargs)

    monkeypatch.setattr(onnx_export, "_export", stops_at_the_second_graph)
    code, _, lines = _export(capsys, out, weights["b"])
    assert code == (130 if failure is KeyboardInterrupt else 1), lines
    assert _contents(out) == before
    assert _leftovers(tmp_path, out) == []
    assert len(calls) == 2 and out not in [path.parent for path in calls]  # the graphs went elsewhere first


def test_bad_calibration_data_is_refused_before_the_model_loads(weights, tmp_path, capsys, monkeypatch):
    import hift.io.checkpoint

    out = tmp_path / "exported"
    assert _export(capsys, out, weights["a"])[0] == 0
    before = _contents(out)

    def no_loading(*args, **kwargs):
        raise AssertionError("the model was loaded before the calibration data was checked")

    monkeypatch.setattr(hift.io.checkpoint, "load_model", no_loading)
    empty = tmp_path / "empty_data"
    (empty / "train" / "sequences").mkdir(parents=True)
    for data, needle in ((tmp_path / "missing", "calibration frames not found"), (empty, "no sequences")):
        code, _, lines = _export(capsys, out, weights["b"], "--int8", "--calibration-data", data)
        assert code == 2
        one_line_error(lines, needle)
        assert _contents(out) == before
    assert _leftovers(tmp_path, out) == []


def test_a_folder_hift_export_did_not_write_is_never_replaced(weights, tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    code, _, lines = _export(capsys, mine, weights["a"])
    assert code == 2
    one_line_error(lines, str(mine), "no hift_onnx.json", "refusing to replace")
    assert _contents(mine) == {"notes.txt": b"keep me"}

    exported = tmp_path / "exported"
    assert _export(capsys, exported, weights["a"])[0] == 0
    (exported / "notes.txt").write_text("keep me too")
    before = _contents(exported)
    code, _, lines = _export(capsys, exported, weights["b"])
    assert code == 2
    one_line_error(lines, "'notes.txt'", "refusing to replace")
    assert _contents(exported) == before


def test_an_empty_folder_and_a_linked_folder_take_the_export(weights, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _export(capsys, empty, weights["a"])[0] == 0
    assert (empty / "hift_onnx.json").is_file()
    link = tmp_path / "link"
    link.symlink_to(empty)
    assert _export(capsys, link, weights["b"])[0] == 0
    assert link.is_symlink() and (empty / "search.onnx").is_file()
    assert _leftovers(tmp_path, empty) == []


def test_a_killed_writers_staging_folder_is_removed_by_the_next_export(weights, tmp_path, capsys):
    import subprocess
    import sys

    from hift.io.atomic import _folder_sibling

    out = tmp_path / "exported"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    leftover = _folder_sibling(out, ".tmp")
    leftover = leftover.with_name(leftover.name.replace(f"-{os.getpid()}-", f"-{int(dead.stdout)}-"))
    leftover.mkdir()
    (leftover / "template.onnx").write_bytes(b"half an export")
    assert _export(capsys, out, weights["a"])[0] == 0
    assert not leftover.exists() and _leftovers(tmp_path, out) == []


def test_half_keeps_batchnorm_statistics_float32_and_the_file_loads(weights, tmp_path, capsys):
    from hift.io.checkpoint import load_model, read_checkpoint, save_checkpoint

    model = _small_model(0)
    norms = [module for module in model.modules() if isinstance(module, torch.nn.BatchNorm2d)]
    norms[0].running_var.fill_(1e6)  # a trained network's variances reach millions; float16 stops at 65504
    name, parameter = next((n, p) for n, p in model.named_parameters() if p.dim() == 4)
    with torch.no_grad():
        parameter.view(-1)[0] = 1e5  # no BatchNorm buffer, out of float16's range all the same
    source = save_checkpoint(tmp_path / "trained.pt", model)
    code, _, lines = cli(capsys, "export", "--format", "checkpoint", tmp_path / "half.pt", "--half",
                         "--weights", source)
    assert code == 0, lines
    stored = read_checkpoint(tmp_path / "half.pt")["state_dict"]
    variance = next(key for key in stored if key.endswith("running_var"))
    assert stored[variance].dtype == torch.float32 and stored[name].dtype == torch.float32
    assert any(value.dtype == torch.float16 for value in stored.values())  # the rest is halved
    loaded = load_model(tmp_path / "half.pt")
    assert float(loaded.state_dict()[variance].max()) == 1e6
    with torch.no_grad():
        features = loaded.extract(torch.rand(1, 3, 127, 127) * 255)
        outputs = loaded.head_forward(loaded.extract(torch.rand(1, 3, 287, 287) * 255), features)
    assert all(bool(torch.isfinite(outputs[key]).all()) for key in ("cls1", "cls2", "loc"))


def test_a_checkpoint_out_naming_a_folder_is_one_line(weights, tmp_path, capsys):
    folder = tmp_path / "somedir"
    code, _, lines = cli(capsys, "export", "--format", "checkpoint", f"{folder}{os.sep}", "--weights", weights["a"])
    assert code == 2
    one_line_error(lines, "ends in a path separator")
    assert not folder.exists()
    folder.mkdir()
    code, _, lines = cli(capsys, "export", "--format", "checkpoint", folder, "--weights", weights["a"])
    assert code == 2
    one_line_error(lines, str(folder), "is a folder")
    assert list(folder.iterdir()) == []


def test_the_manifest_of_a_staged_export_names_files_not_the_staging_folder(weights, tmp_path, capsys):
    out = tmp_path / "exported"
    assert _export(capsys, out, weights["a"])[0] == 0
    assert ".tmp" not in (out / "hift_onnx.json").read_text()
    assert json.loads((out / "hift_onnx.json").read_text())["search"]["file"] == "search.onnx"
