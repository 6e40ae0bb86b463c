"""``hift export --format openvino``: the ONNX graphs and their OpenVINO IR beside the manifest,
which names both; the openvino backend loads the IR where the manifest names it and tracks the
reference sequence as the ONNX graphs do (within 5e-4 px of eager, the bound of every backend),
a manifest naming a missing IR file is one line with exit 2, and the export without the
``openvino`` extra fails before the model loads."""

import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path, track_reference_sequence

pytest.importorskip("onnx", reason="the export needs the 'onnx' extra")

pytestmark = pytest.mark.usefixtures("module_cache")  # OpenVINO's blobs in the module's own cache


@pytest.fixture(scope="module")
def ir_folder(tmp_path_factory):
    import subprocess

    pytest.importorskip("openvino", reason="the 'openvino' extra is not installed")
    out = tmp_path_factory.mktemp("ir") / "exported"
    weights = shared_path("reference", "official_layout_weights.pth")
    # its own process, as a user runs it: OpenVINO's ONNX frontend, which the conversion loads, then
    # lives beside the onnx package's protobuf only there, not in the test process
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-m", "hift", "export", "--format", "openvino", str(out), "--weights",
                           str(weights), "--quiet"], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out


def test_the_manifest_names_the_ir_and_keeps_the_onnx_graphs(ir_folder):
    manifest = json.loads((ir_folder / "hift_onnx.json").read_text())
    assert manifest["format"] == "hift-openvino-ir" and manifest["openvino_version"]
    for branch in ("template", "search"):
        assert manifest[branch]["ir"] == {"xml": f"{branch}.xml", "bin": f"{branch}.bin"}
        assert manifest[branch]["file"] == f"{branch}.onnx"
        for name in (f"{branch}.xml", f"{branch}.bin", f"{branch}.onnx"):
            assert (ir_folder / name).stat().st_size > 0, name
    # float32 weights (OpenVINO's save_model would halve them to float16 by default)
    assert (ir_folder / "search.bin").stat().st_size > 0.95 * (ir_folder / "search.onnx").stat().st_size
    assert not [path.name for path in ir_folder.iterdir() if path.name.startswith(".")]  # no staging left


def test_the_ir_tracks_like_the_onnx_graphs_and_eager(ir_folder, published_model):
    from hift.deploy.backends import EagerBackend
    from hift.deploy.openvino import OpenVinoBackend, load_exported_openvino
    from hift.factory import build_tracker
    from hift.tracking.tracker import HiFTTracker

    sequence = np.load(shared_path("reference", "sequence.npz"))["frames"]
    outputs = json.loads(shared_path("reference", "tracker_outputs.json").read_text())
    from_ir, params = load_exported_openvino(ir_folder, threads=2)
    assert from_ir.template_path.name == "template.xml" and from_ir.search_path.name == "search.xml"
    assert from_ir.offers_search_features and params is not None
    built = build_tracker(str(ir_folder), backend="openvino", threads=2).backend  # the factory's way there
    assert isinstance(built, OpenVinoBackend) and built.search_path == ir_folder / "search.xml"
    from_onnx = OpenVinoBackend(ir_folder / "template.onnx", ir_folder / "search.onnx", threads=2,
                                feature_origin=published_model.search_feature_origin)
    boxes = {name: np.array(track_reference_sequence(HiFTTracker(backend=backend), sequence, outputs)[0])
             for name, backend in (("ir", from_ir), ("onnx", from_onnx), ("eager", EagerBackend(published_model)))}
    against_eager = float(np.abs(boxes["ir"] - boxes["eager"]).max())
    against_onnx = float(np.abs(boxes["ir"] - boxes["onnx"]).max())
    print(f"openvino IR: boxes within {against_eager:.2e} px of eager, {against_onnx:.2e} px of the ONNX graphs")
    assert len(boxes["ir"]) == len(outputs["boxes_xywh"])
    assert against_eager <= 5e-4 and against_onnx <= 5e-4


def test_onnxruntime_still_runs_an_ir_folder(ir_folder):
    pytest.importorskip("onnxruntime")
    from hift.deploy.backends import load_exported

    backend, _ = load_exported(ir_folder, threads=1)
    assert backend.search_path.name == "search.onnx"


@pytest.mark.parametrize("missing", ["search.bin", "template.xml"])
def test_a_manifest_naming_a_missing_ir_file_is_one_line_exit_2(ir_folder, tmp_path, capsys, missing):
    from hift.cli.main import main

    folder = tmp_path / "exported"
    shutil.copytree(ir_folder, folder, copy_function=os.link)  # links: the graphs are not copied
    (folder / missing).unlink()
    frames = tmp_path / "frames"
    frames.mkdir()
    import cv2

    cv2.imwrite(str(frames / "0000.png"), np.zeros((120, 160, 3), np.uint8))
    code = main(["track", str(frames), "--init", "50,40,30,20", "--weights", str(folder), "--backend", "openvino",
                 "--device", "cpu", "--boxes", str(tmp_path / "boxes.txt")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert str(folder / missing) in err[0] and "not found" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "boxes.txt").exists()


def test_a_damaged_ir_file_is_one_line_naming_it(ir_folder, tmp_path):
    from hift.deploy.openvino import load_exported_openvino
    from hift.errors import HiftError

    folder = tmp_path / "exported"
    shutil.copytree(ir_folder, folder, copy_function=os.link)
    (folder / "template.xml").unlink()
    (folder / "template.xml").write_text("<net")  # cut short
    with pytest.raises(HiftError) as raised:
        load_exported_openvino(folder, threads=1)
    message = str(raised.value)
    assert message.startswith(f"{folder / 'template.xml'}: OpenVINO cannot compile the graph (") and "\n" not in message
    assert "Exception from" not in message  # OpenVINO's source locations are left out


def test_format_openvino_without_the_extra_fails_before_the_model_loads(tmp_path, capsys, monkeypatch):
    import hift.io.checkpoint
    from hift.cli.main import main

    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino raises ImportError

    def no_loading(*args, **kwargs):
        raise AssertionError("the model was loaded before the missing extra was found")

    monkeypatch.setattr(hift.io.checkpoint, "load_model", no_loading)
    code = main(["export", "--format", "openvino", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert "openvino extra" in err[0] and "hift-tracker[openvino]" in err[0]
    assert not (tmp_path / "out").exists()
