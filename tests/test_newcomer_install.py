"""The gui extra installs beside every other distribution without sharing a file (so installing
[gui], then [onnx], then [test] keeps --show working), and `hift doctor` says what is installed.

The same sequence of installs in a fresh virtual environment is the CI job `.ci/gui_extras`."""

from __future__ import annotations

import importlib.metadata as metadata
from pathlib import Path

import pytest

from hift.cli import doctor_cmd
from hift.cli.main import main

ROOT = Path(__file__).resolve().parents[1]


def _extras():
    tomllib = pytest.importorskip("tomllib", reason="tomllib (Python 3.11+) reads pyproject.toml")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return {"": project["dependencies"], **project["optional-dependencies"]}


def _files_by_distribution():
    """{normalised distribution name: set of the paths it installed, relative to its site folder}."""
    owned = {}
    for dist in metadata.distributions():
        paths = {str(f) for f in (dist.files or []) if f.parts and not f.parts[0].endswith((".dist-info", ".data"))
                 and ".." not in f.parts and f.suffix != ".pyc"}
        owned.setdefault(doctor_cmd.normalise(dist.metadata["Name"]), set()).update(paths)
    return owned


def test_the_gui_extra_shares_no_file_with_any_installed_distribution():
    gui = doctor_cmd.extras_of([f"{r}; extra == 'gui'" for r in _extras()["gui"]])["gui"]
    owned = _files_by_distribution()
    missing = [name for name in gui if doctor_cmd.normalise(name) not in owned]
    if missing:
        pytest.skip(f"the gui extra is not installed here ({', '.join(missing)}): pip install -e \".[gui]\"")
    for name in gui:
        mine = owned[doctor_cmd.normalise(name)]
        assert not any(path.split("/")[0] == "cv2" for path in mine), name  # the module of every OpenCV wheel
        for other, theirs in owned.items():
            if other != doctor_cmd.normalise(name):
                shared = mine & theirs
                assert not shared, f"{name} and {other} both install {sorted(shared)[:3]}"


def test_the_core_requirement_gives_cv2_one_owner_whose_files_are_on_disk():
    owners = doctor_cmd.module_owners("cv2")
    assert owners and any(matches for _, _, matches in owners), owners
    core = {doctor_cmd.normalise(n) for n in doctor_cmd.extras_of(_extras()[""])[""]}
    assert any(doctor_cmd.normalise(name) in core for name, _, _ in owners), owners


def test_extras_are_read_from_requirement_lines():
    lines = ["numpy>=1.21", "onnx>=1.14; extra == \"onnx\"", "onnxruntime >=1.16 ; extra == 'onnx'",
             "pygame>=2.1; extra == \"gui\"", "six; python_version < '4' and extra == \"test\""]
    assert doctor_cmd.extras_of(lines) == {"": ["numpy"], "onnx": ["onnx", "onnxruntime"], "gui": ["pygame"],
                                           "test": ["six"]}


def test_doctor_says_the_opencv_build_window_backends_and_extras(capsys):
    from hift.io.display import opencv_has_gui, window_system

    assert main(["doctor"]) == 0
    lines = capsys.readouterr().out.splitlines()
    opencv = [line for line in lines if line.startswith("opencv ")]
    assert len(opencv) == 1 and ("headless" in opencv[0]) != opencv_has_gui(), opencv
    assert "files of opencv" in opencv[0]
    window = [line for line in lines if line.startswith("window for --show: ")]
    assert len(window) == 1 and window[0].split(": ", 1)[1].startswith(window_system() or "none"), window
    for backend in ("fused", "eager", "onnxruntime", "int8", "openvino"):
        line = [text for text in lines if text.startswith(f"backend {backend}: ")]
        assert len(line) == 1 and line[0].split(": ", 1)[1].split()[0] in ("yes", "no"), (backend, lines)
    onnxruntime_imports = doctor_cmd.importable("onnxruntime")[0]
    assert any(line.startswith(f"backend onnxruntime: {'yes' if onnxruntime_imports else 'no'}") for line in lines)
    assert any(line.startswith("torch ") for line in lines) and any(line.startswith("hift ") for line in lines)
    try:
        metadata.version("hift-tracker")
    except metadata.PackageNotFoundError:
        assert any(line.startswith("extras: unknown") for line in lines)
    else:
        assert any(line.startswith("core requirements: ") for line in lines)
        assert any(line.startswith("extra test: installed") for line in lines)  # pytest runs this
