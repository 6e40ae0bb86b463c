"""The user documentation agrees with the code it describes."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_model_card_speaks_of_the_model_not_of_work_periods():
    text = (ROOT / "MODEL.md").read_text()
    assert not re.search(r"\bsessions?\b", text, re.IGNORECASE)
