"""The user documentation agrees with the code it describes."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_model_card_speaks_of_the_model_not_of_work_periods():
    text = (ROOT / "MODEL.md").read_text()
    assert not re.search(r"\bsessions?\b", text, re.IGNORECASE)


def test_package_offers_entry_points_lazily():
    """``import hift`` stays torch-free; the entry points import their modules on first use."""
    import subprocess
    import sys

    code = ("import sys, hift; assert 'torch' not in sys.modules, 'import hift pulled in torch'; "
            "assert {'HiFTTracker', 'load_model', 'TrackerParams'} <= set(dir(hift)); "
            "from hift.tracking.tracker import HiFTTracker; from hift.io.checkpoint import load_model; "
            "from hift.tracking.params import TrackerParams; "
            "assert hift.HiFTTracker is HiFTTracker and hift.load_model is load_model; "
            "assert hift.TrackerParams is TrackerParams; "
            "from hift import HiFTTracker as T; assert T is HiFTTracker; "
            "import pytest\n"
            "with pytest.raises(AttributeError): hift.no_such_name")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_readme_names_every_tracker_parameter():
    from dataclasses import fields

    from hift.tracking.params import TrackerParams

    text = (ROOT / "README.md").read_text()
    start = text.index("- `--param NAME=VALUE`")
    bullet = text[start:text.index("\n\n", start)]
    named = set(re.findall(r"`([a-z0-9_]+)`", bullet))
    missing = [f.name for f in fields(TrackerParams) if f.name not in named]
    assert not missing, f"README's --param list lacks {missing}"


def test_train_help_lists_every_shipped_preset(capsys):
    import pytest

    from hift.cli.main import main

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    presets = sorted(p.stem for p in (ROOT / "src" / "hift" / "configs").glob("*.yaml"))
    assert presets and all(re.search(rf"\b{name}\b", help_text) for name in presets), presets


LONG_COMMANDS = ["test", "train", "prepare", "track", "demo", "bench", "eval", "export"]


def test_every_long_command_takes_quiet(capsys):
    import pytest

    from hift.cli.main import build_parser

    parser = build_parser()
    for command in LONG_COMMANDS:
        with pytest.raises(SystemExit):
            parser.parse_args([command, "--help"])
        assert "--quiet" in capsys.readouterr().out, command
    # the older spelling still works where it existed, hidden from the help
    for command, extra in (("train", []), ("prepare", ["vid", "--root", "r", "--out", "o"])):
        assert parser.parse_args([command, *extra, "--no-progress"]).quiet, command
        with pytest.raises(SystemExit):
            parser.parse_args([command, "--help"])
        assert "--no-progress" not in capsys.readouterr().out, command


def test_readme_names_the_peer_files_the_code_looks_for():
    from hift.tracking.nanotrack_v3 import BACKBONE_ONNX, HEAD_ONNX
    from hift.tracking.peers import NANO3_WEIGHTS, NANO_BACKBONE, NANO_NECKHEAD, VIT_NET

    text = (ROOT / "README.md").read_text()
    for name in (NANO_BACKBONE, NANO_NECKHEAD, NANO3_WEIGHTS, VIT_NET, BACKBONE_ONNX, HEAD_ONNX):
        assert f"`{name}`" in text, name
