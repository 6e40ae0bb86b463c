"""The run record of a results folder (``.hift_run.json``): what produced each result file in it.

A *record* is a small dict naming a run (for ``hift test``: the tracker and, for hift, the weights'
digest, ``--param`` and backend). The file holds every record that wrote into the folder, by id,
which record wrote each finished sequence, and the record of the run that started last::

    {"format": 2, "current": ID, "records": {ID: record, ...}, "sequences": {name: ID, ...}}

It is written before the first sequence is tracked and again as each sequence finishes, every time
by an atomic rename, under a lock on the folder (shards of one run write into one folder at once).
So after a crash, a kill -9 or a full disk it always says what made what is there: a result file
without an entry was written by the ``current`` run (each run records itself before it tracks).
A record of the older format (the record alone, written at the end of a run) stands for every
result file present.

A resume or a shard is refused when any record in the folder differs from its own (one line naming
the difference); ``hift eval`` refuses a folder whose sequences carry different records.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path
from typing import Dict, Iterable, Iterator, Optional, Tuple

from hift.errors import InputError
from hift.io.atomic import write_text_atomic

RECORD_NAME = ".hift_run.json"
FORMAT = 2
IGNORED_KEYS = ("weights",)  # the weights' file name: a moved or renamed file is the same weights


def record_id(record: Dict) -> str:
    """A short digest of what makes a run (its record less :data:`IGNORED_KEYS`)."""
    essential = {k: v for k, v in record.items() if k not in IGNORED_KEYS}
    return hashlib.sha256(json.dumps(essential, sort_keys=True).encode()).hexdigest()[:16]


def _result_names(folder: Path) -> Iterator[str]:
    """Sequence names of the result files in ``folder`` (``<seq>.txt``, not ``<seq>_time.txt``)."""
    if folder.is_dir():
        for path in sorted(folder.iterdir()):
            if path.suffix == ".txt" and not path.name.startswith(".") and not path.stem.endswith("_time"):
                yield path.stem


def read_records(folder: Path) -> Optional[Dict]:
    """The folder's run records in the current format (None without a readable record file)."""
    path = Path(folder) / RECORD_NAME
    try:
        stored = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as error:
        raise InputError(f"{path}: unreadable run record ({getattr(error, 'strerror', None) or error}); "
                         "remove it to start the folder afresh") from None
    if not isinstance(stored, dict):
        raise InputError(f"{path}: not a run record")
    if stored.get("format") != FORMAT:  # the older format: one record for everything present
        ident = record_id(stored)
        return {"format": FORMAT, "current": ident, "records": {ident: stored},
                "sequences": {name: ident for name in _result_names(Path(folder))}}
    return stored


def _settled(records: Dict, folder: Path) -> Dict:
    """``records`` with each result file that has no entry given to the run that started last."""
    current = records.get("current")
    sequences = dict(records.get("sequences", {}))
    if current is not None:
        for name in _result_names(folder):
            sequences.setdefault(name, current)
    return {**records, "sequences": sequences}


def _write(folder: Path, records: Dict) -> None:
    write_text_atomic(Path(folder) / RECORD_NAME, json.dumps(records, indent=1, sort_keys=True) + "\n")


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """An exclusive lock on ``folder`` itself (no lock file), for a read-modify-write of its record."""
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks on folders; shards there write one at a time
        yield
        return
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX)
        yield
    finally:
        os.close(descriptor)  # releases the lock


def first_difference(stored: Dict, record: Dict) -> Optional[Tuple[str, object, object]]:
    """(key, stored value, this run's value) of the first key in which two records differ, None if they agree."""
    for key in sorted(set(stored) | set(record)):
        if key in IGNORED_KEYS or stored.get(key) == record.get(key):
            continue
        if key == "weights_sha256":
            was, now = stored.get("weights"), record.get("weights")
            return "weights", was if was != now else f"{was} with other contents", now
        return key, stored.get(key), record.get(key)
    return None


class RunRecords:
    """The records of one run writing into ``folder``: :meth:`check` when the run is set up,
    :meth:`begin` before it tracks anything, :meth:`finished` after each sequence. With ``resume``
    or a ``shard``, a folder holding results of another record is refused."""

    def __init__(self, folder: Path, record: Dict, resume: bool = False, shard: Optional[str] = None):
        self.folder, self.record, self.ident = Path(folder), dict(record), record_id(record)
        self.option = "--resume" if resume else (f"--shard {shard}" if shard else None)

    def check(self) -> "RunRecords":
        """Refuse now (InputError, one line) what :meth:`begin` would refuse; writes nothing."""
        if self.option and (self.folder / RECORD_NAME).is_file():
            self._refuse_others(_settled(read_records(self.folder), self.folder))
        return self

    def begin(self) -> None:
        """Record this run in the folder (created if need be), checked again under the lock."""
        from hift.io.atomic import ensure_folder, remove_stale_temporaries

        ensure_folder(self.folder)
        with _locked(self.folder):
            remove_stale_temporaries(self.folder, Path(RECORD_NAME).stem)  # a record write cut off by kill -9
            records = _settled(read_records(self.folder) or {"records": {}, "sequences": {}}, self.folder)
            if self.option:
                self._refuse_others(records)
            records["records"] = {**records.get("records", {}), self.ident: self.record}
            records.update(format=FORMAT, current=self.ident)
            _write(self.folder, records)

    def start(self) -> "RunRecords":
        """:meth:`check` and :meth:`begin` at once."""
        self.check().begin()
        return self

    def _refuse_others(self, records: Dict) -> None:
        option = self.option
        used = set(records.get("sequences", {}).values()) | {records.get("current")}
        for ident in sorted(i for i in used if i is not None and i != self.ident):
            difference = first_difference(records["records"].get(ident, {}), self.record)
            key, was, now = difference or ("record", ident, self.ident)
            raise InputError(f"{option}: {self.folder} holds results of another run ({key} {was!r}, this run "
                             f"{now!r}); give the options of that run, or write into another --name")

    def finished(self, sequence: str) -> None:
        """Record that ``sequence``'s result file, now in place, is this run's."""
        with _locked(self.folder):
            records = _settled(read_records(self.folder) or {}, self.folder)
            records.setdefault("records", {})[self.ident] = self.record
            records.setdefault("current", self.ident)
            records["sequences"] = {**records.get("sequences", {}), sequence: self.ident}
            records["format"] = FORMAT
            _write(self.folder, records)


    def add_startup(self, seconds: float) -> None:
        """Add ``seconds`` of one-time start-up (the fused backend's tuning, ...) to this run's
        total under ``startup_seconds``: kept out of the per-frame time files, so that their FPS is
        the tracking speed."""
        with _locked(self.folder):
            records = _settled(read_records(self.folder) or {}, self.folder)
            startup = records.setdefault("startup_seconds", {})
            startup[self.ident] = round(startup.get(self.ident, 0.0) + float(seconds), 3)
            _write(self.folder, records)


def check_consistent(folder: Path, sequences: Optional[Iterable[str]] = None) -> None:
    """InputError when the result files of ``folder`` (those of ``sequences``, or all) were written
    by runs with different records: scoring them together would mix two trackers or models."""
    records = read_records(folder)
    if records is None:
        return
    records = _settled(records, Path(folder))
    wanted = None if sequences is None else set(sequences)
    by_record: Dict[str, str] = {}
    for name, ident in sorted(records.get("sequences", {}).items()):
        if (wanted is None or name in wanted) and (Path(folder) / f"{name}.txt").is_file():
            by_record.setdefault(ident, name)
    if len(by_record) < 2:
        return
    (first, seq_a), (second, seq_b) = sorted(by_record.items(), key=lambda item: item[1])[:2]
    stored = records.get("records", {})
    key, was, now = first_difference(stored.get(first, {}), stored.get(second, {})) or ("record", first, second)
    raise InputError(f"{folder}: mixes the results of {len(by_record)} runs ({seq_a}: {key} {was!r}; {seq_b}: "
                     f"{key} {now!r}); rerun the odd sequences with the same options, or score them apart")
