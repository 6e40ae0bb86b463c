"""The logs of a training run: ``train_log.csv`` and ``validation.csv`` (:class:`CsvLog`; a
resumed run drops the rows past its step, :func:`drop_rows_after`), TensorBoard events
(:func:`tensorboard_writer`), the pairs/s meter of one call of ``Trainer.train``
(:class:`RunMeter`) and the summary line of ``hift train`` (:func:`format_summary`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import time
from pathlib import Path
from typing import Dict, Sequence

from hift.io.atomic import write_text_atomic


class CsvLog:
    """Append rows to a CSV file, writing the header when the file is new (resume appends)."""

    def __init__(self, path: Path, fields: Sequence[str]):
        self.path = Path(path)
        self.fields = list(fields)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._file = open(self.path, "a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self.fields, extrasaction="ignore")
        if new:
            self._writer.writeheader()
            self._file.flush()

    def write(self, row: Dict) -> None:
        self._writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def drop_rows_after(path: Path, step: int) -> int:
    """Remove the rows of a CSV log whose ``step`` is past ``step`` (a resumed run redoes those
    steps and logs them again); rewritten atomically. Returns how many rows were dropped."""
    path = Path(path)
    if not path.is_file():
        return 0
    with open(path, newline="") as stream:
        reader = csv.DictReader(stream)
        fields, rows = reader.fieldnames, list(reader)
    if not fields or "step" not in fields:
        return 0

    def keep(row):
        try:
            return int(row["step"]) <= step
        except (TypeError, ValueError):
            return False  # a row cut off by a kill

    kept = [row for row in rows if keep(row)]
    if len(kept) == len(rows):
        return 0
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=fields, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(kept)
    write_text_atomic(path, text.getvalue())
    return len(rows) - len(kept)


def tensorboard_writer(folder: Path):
    """A TensorBoard ``SummaryWriter`` on ``folder``, or None without tensorboard."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed (or broken): the CSV log is enough
        return None
    return SummaryWriter(str(folder))


@dataclasses.dataclass
class RunMeter:
    """What one call of :meth:`Trainer.train` measures: its start, the pairs/s rate (the pairs of
    this run over the seconds since it started, as the summary line counts them), the last step's
    values and whether it was stopped."""

    start_step: int
    start_time: float = dataclasses.field(default_factory=time.perf_counter)
    pairs: int = 0
    rate: float = float("nan")
    last: Dict[str, float] = dataclasses.field(default_factory=dict)
    stopped: bool = False

    def record(self, losses: Dict[str, float], lr: float, batch_size: int) -> Dict[str, float]:
        """The values of the step that just ended (losses, ``lr``, ``pairs_per_s``)."""
        self.pairs += batch_size
        self.rate = self.pairs / max(time.perf_counter() - self.start_time, 1e-9)
        self.last = {**losses, "lr": lr, "pairs_per_s": self.rate}
        return self.last


def format_summary(summary: Dict) -> str:
    """The one summary line printed at the end of ``hift train``."""
    best = summary.get("best_auc")
    parts = [f"hift train: {summary['steps']} step{'' if summary['steps'] == 1 else 's'} ({summary['steps_run']} "
             f"this run), epoch {summary['epoch']}",
             f"loss {summary['loss']:.4f}", f"{summary['pairs_per_s']:.1f} pairs/s",
             f"best val AUC {best:.3f}" if best is not None else "no validation",
             f"{summary['skipped_images']} unreadable images skipped",
             f"checkpoint {summary['checkpoint']}"]
    if summary.get("pairs_seen") is not None:
        eta = summary.get("eta_s")
        parts.insert(1, f"{summary['pairs_seen']} pairs seen" + (f", about {eta / 3600:.1f} h to the last epoch" if eta else ""))
    if summary.get("skipped_steps"):
        parts.insert(3, f"{summary['skipped_steps']} non-finite steps skipped")
    return ", ".join(parts)
