"""What made a results folder: the tracker and, for hift, the weights, ``--param`` and backend.

``hift test`` writes it beside the result files (``.hift_run.json``) and ``--resume`` compares it
with the run it continues, so that one folder never mixes the boxes of two models.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Dict, Optional

from hift.errors import InputError
from hift.io.atomic import write_text_atomic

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


def check_record(folder: Path, record: Dict, resume: bool) -> None:
    """With ``resume``: refuse to continue a folder made by another run (InputError naming the
    difference). A folder without a record (or a new run) passes."""
    path = Path(folder) / RECORD_NAME
    if not (resume and path.is_file()):
        return
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    if not isinstance(stored, dict):
        return
    for key in sorted(set(stored) | set(record)):
        if key not in ("weights", "startup_seconds") and stored.get(key) != record.get(key):
            what = "weights" if key == "weights_sha256" else key
            was = stored.get("weights") if key == "weights_sha256" else stored.get(key)
            now = record.get("weights") if key == "weights_sha256" else record.get(key)
            raise InputError(f"--resume: {folder} holds results of another run ({what} {was!r}, this run "
                             f"{now!r}{' with other contents' if was == now else ''}); give the options of "
                             "that run, or write into another --name")


def write_record(folder: Path, record: Dict) -> None:
    """Write the record beside the results, once there are results (a run replaces an older record)."""
    if Path(folder).is_dir():
        write_text_atomic(Path(folder) / RECORD_NAME, json.dumps(record, indent=1, sort_keys=True) + "\n")
