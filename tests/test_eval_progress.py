"""Long work shows a progress bar on standard error, and --quiet silences it: hift eval, hift
export (and its int8 calibration), hift prepare."""

from __future__ import annotations

import pytest

from conftest import shared_path
from hift.cli.main import main


def test_eval_shows_progress_unless_quiet(tmp_path, capsys):
    root = shared_path("data", "benchmarks", "DTB70")
    results = shared_path("data", "benchmarks", "results")
    args = ["eval", "--dataset", "DTB70", "--root", str(root), "--results", str(results), "--trackers", "SiamAPN"]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "scoring DTB70: " in err and "result/s" in err
    assert main(args + ["--quiet"]) == 0
    assert "scoring" not in capsys.readouterr().err


def test_export_and_calibration_show_progress_unless_quiet(tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    from hift.deploy.quantize import quantize_search_graph
    from hift.io.checkpoint import default_weights_path, load_model

    assert main(["export", "--format", "onnx", str(tmp_path / "a")]) == 0
    captured = capsys.readouterr()
    assert "hift export: " in captured.err and "step" in captured.err and "wrote" in captured.out
    assert main(["export", "--format", "onnx", str(tmp_path / "b"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    shared_path("data", "train", "sequences")  # the calibration frames
    quantize_search_graph(load_model(default_weights_path()), tmp_path / "a" / "search.onnx", tmp_path / "int8.onnx",
                          tmp_path / "a" / "template.onnx", frames=2, progress=True)
    assert "int8 calibration" in capsys.readouterr().err
