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
