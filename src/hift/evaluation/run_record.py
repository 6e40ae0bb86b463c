"""What made a results folder: the tracker and, for hift, the weights, ``--param`` and backend.

``hift test`` writes it beside the result files (``.hift_run.json``) and ``--resume`` compares it
with the run it continues, so that one folder never mixes the boxes of two models.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Dict, Optional


RECORD_NAME = ".hift_run.json"


def _file_digest(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def make_record(tracker: str, weights: Optional[str] = None, params=(), backend: Optional[str] = None) -> Dict:
    """The record of a run of ``tracker``; the weights are named by content (a moved file is the same)."""
    record: Dict = {"tracker": tracker}
    if tracker == "hift":
        from hift.factory import parse_params, resolve_weights

        path = resolve_weights(weights)
        record.update(weights=Path(path).name, weights_sha256=_file_digest(path) if Path(path).is_file() else "",
                      param=dict(sorted(parse_params(params).items())), backend=backend or "")
    return record
