"""Result files in the pysot format: one ``x,y,w,h`` line per frame, and ``<seq>_time.txt``.

Reading is tolerant of what other toolkits write: commas, tabs or spaces (mixed too) between
values, ``nan``/``NaN`` values (kept as NaN, with a warning, and scored as a failed frame) and
trailing blank lines; for scoring, :func:`fit_to_frames` accepts a file of another length than
the ground truth, with a warning. Anything else (a word, a line with other than 4 values, a blank line
between boxes) is an InputError naming ``file:line``, because a silently skipped line would shift
every later frame against its ground truth.
"""

from __future__ import annotations

import contextlib
import sys
import warnings
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional, Sequence, Union

import numpy as np

from hift.errors import InputError
from hift.io.atomic import write_text_atomic
# the reader of box files (results and annotations alike) is hift.io.ground_truth's
from hift.io.ground_truth import ABSURD, ResultWarning, parse_boxes, read_boxes  # noqa: F401



def fit_to_frames(boxes: np.ndarray, n_frames: int, source: str = "<result>") -> np.ndarray:
    """``boxes`` made one per frame, with a warning: extra lines are dropped, missing ones are NaN.

    pytracking's rule for a length mismatch (warn, keep going); the missing frames at the end are
    scored as failed, so an unfinished run scores low instead of stopping the whole evaluation.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    if len(boxes) == n_frames:
        return boxes
    if len(boxes) > n_frames:
        warnings.warn(ResultWarning(
            f"{source}: {len(boxes)} boxes for {n_frames} ground-truth frames; lines after {n_frames} ignored"))
        return boxes[:n_frames]
    warnings.warn(ResultWarning(
        f"{source}: {len(boxes)} boxes for {n_frames} ground-truth frames; the missing "
        f"{n_frames - len(boxes)} scored as failed frames"))
    return np.vstack([boxes, np.full((n_frames - len(boxes), 4), np.nan)])


def format_boxes(boxes: Iterable[Sequence[float]]) -> str:
    """pysot text: ``x,y,w,h`` per line, 4 decimals (rounding changes no score by 1e-5)."""
    from hift.tracking.run import format_boxes as format_pysot

    return format_pysot(boxes, decimals=4)


def write_boxes(path: Union[str, Path], boxes: Iterable[Sequence[float]]) -> None:
    """Write a result file atomically."""
    write_text_atomic(path, format_boxes(boxes))


def write_times(path: Union[str, Path], seconds: Iterable[float]) -> None:
    """Write seconds per frame, one per line, atomically."""
    write_text_atomic(path, "".join(f"{float(t):.6f}\n" for t in seconds))


def _time_lines(path: Path):
    """(seconds, line numbers) of a time file: the first value of each non-blank line."""
    try:
        text = path.read_text()
    except OSError as error:
        raise InputError(f"{path}: cannot read ({error.strerror or error})") from None
    values, lines = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values.append(float(line.strip().split(",")[0]))
        except ValueError:
            raise InputError(f"{path}:{number}: not a number: {line.strip()[:60]!r}") from None
        lines.append(number)
    return np.asarray(values, dtype=np.float64), lines


def read_times(path: Union[str, Path]) -> np.ndarray:
    """Read a time file (seconds per frame, one per line)."""
    return _time_lines(Path(path))[0]


def some_names(names: Sequence[str], most: int = 5) -> str:
    """``names`` for a warning line: the first ``most``, then how many more (``a, b and 3 more``)."""
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def warn_untimed(untimed: Sequence[Path], sequences: int, expected: Optional[Callable[[Path], str]] = None) -> None:
    """One warning per result of ``untimed`` (of ``sequences`` scored) that has no time file, its
    sequence left out of FPS (``expected``: the time file's name to say for a result). Results of
    which none has a time file (another toolkit's) have no FPS, and nothing is said."""
    if len(untimed) < sequences:
        for path in untimed:
            named = f" ({expected(path)})" if expected else ""
            warnings.warn(ResultWarning(f"{path}: no time file{named}; its sequence left out of FPS"))


def usable_times(path: Union[str, Path], frames: Optional[int] = None, allow_nan: bool = False,
                 left_out: str = "its sequence left out of FPS") -> Optional[np.ndarray]:
    """The seconds per frame of the time file ``path``, or None, with one warning naming the file
    (and ``left_out`` saying what follows), when they cannot time their result: no values, a
    count other than ``frames`` (the result's boxes), a negative value, or one not finite (NaN
    allowed with ``allow_nan``, got10k's mark of an untimed frame). A wrong time would move the
    FPS without a word; a sequence without a usable one is left out of it instead."""
    path = Path(path)
    times, lines = _time_lines(path)
    where, problem = str(path), None
    if len(times) == 0:
        problem = "holds no times"
    elif frames is not None and len(times) != frames:
        problem = f"{len(times)} times for {frames} result boxes"
    else:
        with np.errstate(invalid="ignore"):
            bad = (times < 0) | (np.isinf(times) if allow_nan else ~np.isfinite(times))
        if np.any(bad):
            index = int(np.argmax(bad))
            where, problem = f"{path}:{lines[index]}", f"time {times[index]:g} is negative or not finite"
    if problem is None:
        return times
    warnings.warn(ResultWarning(f"{where}: {problem}; {left_out}"))
    return None


def result_path(results_dir: Union[str, Path], dataset: str, tracker: str, sequence: str) -> Path:
    """``results_dir/<dataset>/<tracker>/<sequence>.txt``."""
    return Path(results_dir) / dataset / tracker / f"{sequence}.txt"


def time_path(result_file: Union[str, Path]) -> Path:
    """``<seq>_time.txt`` beside the result file."""
    result_file = Path(result_file)
    return result_file.with_name(result_file.stem + "_time.txt")


def find_time_file(result_file: Union[str, Path]) -> Optional[Path]:
    """The time file of a result: ``<seq>_time.txt`` beside it, or got10k's ``times/<seq>_time.txt``."""
    result_file = Path(result_file)
    for candidate in (time_path(result_file), result_file.parent / "times" / (result_file.stem + "_time.txt")):
        if candidate.is_file():
            return candidate
    return None


@contextlib.contextmanager
def warnings_to_stderr() -> Iterator[None]:
    """Show :class:`ResultWarning` as one ``hift: warning: ...`` line each on stderr (for the CLI),
    on a line of its own above any progress bar."""
    from tqdm import tqdm

    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, ResultWarning):
            tqdm.write(f"hift: warning: {message}", file=sys.stderr)
        else:
            previous(message, category, filename, lineno, file, line)

    with warnings.catch_warnings():
        warnings.simplefilter("always", ResultWarning)
        warnings.showwarning = show
        try:
            yield
        finally:
            warnings.showwarning = previous
