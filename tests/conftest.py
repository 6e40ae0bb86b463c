"""Shared test fixtures. Data in ../shared is optional: tests that need it skip with a reason."""

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def shared_path(*parts: str) -> Path:
    """Path under ../shared, or skip the test with a clear reason when it is absent."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (the shared reference/data folder beside the checkout); not present")
    return path


@pytest.fixture
def reference_dir() -> Path:
    return shared_path("reference")
