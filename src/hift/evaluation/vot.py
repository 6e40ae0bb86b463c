"""VOT's reset-based short-term protocol (convention ``vot``), as vot-toolkit 0.9 defines it.

Running (``hift test --protocol vot``, vot-toolkit's ``SupervisedExperiment``): the tracker is
initialised on frame 0 with the ground-truth region as a rectangle (a polygon's bounding box; a
frame without a target is passed over to the next one with a target); on
each later frame, an overlap with the ground truth <= 0 is a failure: that frame is marked ``2``,
the next ``SKIP_INITIALIZE`` - 1 frames ``0`` (not tracked), and the tracker is re-initialised
``SKIP_INITIALIZE`` (5) frames after the failure, that frame marked ``1``. The trajectory is written
as vot-toolkit writes it: ``RESULTS/<dataset>/<tracker>/baseline/<seq>/<seq>_001.txt``, one line per
frame (``1``, ``2``, ``0`` or ``x,y,w,h``), and ``<seq>_001_time.value``.

Measures (``hift eval --convention vot``; vot-toolkit's ``supervised`` analyses):

- overlap: regions rasterised to pixels inside the image as vot-toolkit does (coordinates rounded,
  a rectangle covering pixels ``x .. x+w-1``, polygons by its scan-line rule); a special or NaN
  region is empty; two empty regions overlap 1;
- accuracy: per sequence the mean overlap of the frames not marked, leaving out ``BURNIN`` (10)
  frames from each initialisation on; robustness: the failures of a sequence; both averaged over
  repetitions, then over sequences weighted by their length;
- EAO: every run from an initialisation to its failure (padded with 0 to the longest run) or to the
  sequence end (not padded), the expected average overlap curve over run lengths, and its mean over
  the length interval ``[low, high]`` (VOT2016-2018: 100..356).

Ground truth is read as VOT writes it: ``x,y,w,h`` or ``x1,y1,...,xn,yn`` (a polygon) per line,
``nan`` values meaning no target.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Sequence as Seq, Tuple, Union

import numpy as np

from hift.errors import InputError
from hift.evaluation.benchmarks import Benchmark, Sequence

SKIP_INITIALIZE = 5
FAILURE_OVERLAP = 0.0
BURNIN = 10
EAO_INTERVAL = (100, 356)

INITIALIZATION, FAILURE, UNKNOWN = 1, 2, 0

#: A region: None (empty), a (4,) rectangle x, y, w, h or an (N, 2) polygon.
Region = Optional[np.ndarray]
#: A trajectory entry: an int code (1 init, 2 failure, 0 unknown) or a region.
Entry = Union[int, np.ndarray]


# --- regions -------------------------------------------------------------------------------------

def parse_region(line: str, source: str = "<region>") -> Region:
    """A ground-truth line as VOT writes it: 4 values (rectangle), 6+ even (polygon), NaN = empty."""
    fields = [f for f in re.split(r"[,\s]+", line.strip()) if f]
    try:
        values = np.array([float(f) for f in fields])
    except ValueError:
        raise InputError(f"{source}: not a region: {line.strip()[:60]!r}") from None
    if len(values) == 4:
        return None if np.isnan(values).any() else values
    if len(values) >= 6 and len(values) % 2 == 0:
        return None if np.isnan(values).any() else values.reshape(-1, 2)
    raise InputError(f"{source}: a region has 4 values or an even number >= 6, got {len(values)}")


def read_regions(path: Path) -> List[Region]:
    """Every region of a VOT ``groundtruth.txt``."""
    try:
        lines = [line for line in path.read_text().splitlines() if line.strip()]
    except OSError as error:
        raise InputError(f"{path}: cannot read ({error.strerror or error})") from None
    if not lines:
        raise InputError(f"{path}: no regions")
    return [parse_region(line, f"{path}:{k}") for k, line in enumerate(lines, start=1)]


def as_rectangle(region: Region) -> Optional[np.ndarray]:
    """vot-toolkit's conversion to a rectangle: a polygon's bounding box (w = right - left)."""
    if region is None or region.ndim == 1:
        return region
    left, top = region.min(axis=0)
    right, bottom = region.max(axis=0)
    return np.array([left, top, right - left, bottom - top])


def region_bounds(region: Region) -> Tuple[int, int, int, int]:
    """Pixel bounds (left, top, right, bottom) of a rounded region; (0, 0, 0, 0) for an empty one."""
    if region is None:
        return (0, 0, 0, 0)
    data = np.round(region)
    if data.ndim == 1:
        x, y, w, h = data
        return (int(round(x)), int(round(y)), int(round(x + w - 1)), int(round(y + h - 1)))
    return (int(round(data[:, 0].min())), int(round(data[:, 1].min())),
            int(round(data[:, 0].max())), int(round(data[:, 1].max())))


def rasterize_rectangle(rect: np.ndarray, bounds: Tuple[int, int, int, int]) -> np.ndarray:
    """Pixels ``x .. x+w-1``, ``y .. y+h-1`` of a rounded rectangle inside ``bounds``."""
    mask = np.zeros((bounds[3] - bounds[1] + 1, bounds[2] - bounds[0] + 1), dtype=bool)
    x, y, w, h = np.round(rect)
    if x > bounds[2] or x + w - 1 < bounds[0] or y > bounds[3] or y + h - 1 < bounds[1]:
        return mask
    left, top = int(max(0, x - bounds[0])), int(max(0, y - bounds[1]))
    # vot-toolkit limits the far edges by the absolute bound; slicing stops at the mask's edge anyway
    right, bottom = int(min(bounds[2], x + w - 1 - bounds[0])), int(min(bounds[3], y + h - 1 - bounds[1]))
    mask[top:bottom + 1, left:right + 1] = True
    return mask


def _row_nodes(polygon: np.ndarray, row: int) -> List[int]:
    """x positions where the edges of ``polygon`` cross pixel row ``row`` (vot-toolkit's node rule), sorted."""
    nodes = []
    count = len(polygon)
    for i in range(count):
        (xi, yi), (xj, yj) = polygon[i], polygon[i - 1]
        crosses = ((yi <= row < yj) or (yj <= row < yi) or (yi < row <= yj) or (yj < row <= yi)
                   or (yi == yj == row))
        if crosses:
            nodes.append(int(xi + (row - yi) / (yj - yi) * (xj - xi)) if yj != yi else int(xi))
    return sorted(nodes)


def rasterize_polygon(points: np.ndarray, bounds: Tuple[int, int, int, int]) -> np.ndarray:
    """Scan-line fill of a rounded polygon inside ``bounds``, node pairs inclusive, as vot-toolkit fills."""
    width, height = bounds[2] - bounds[0] + 1, bounds[3] - bounds[1] + 1
    mask = np.zeros((height, width), dtype=bool)
    polygon = np.round(points) - np.array([bounds[0], bounds[1]])
    for row in range(height):
        nodes = _row_nodes(polygon, row)
        i = 0
        while i < len(nodes) - 1 and nodes[i] < width:
            if nodes[i] == nodes[i + 1] and i < len(nodes) - 2:  # a vertex on the row: skip the first copy
                i += 1
                continue
            if nodes[i + 1] >= 0:
                mask[row, max(nodes[i], 0):min(nodes[i + 1], width - 1) + 1] = True
            i += 2
    return mask


def rasterize(region: Region, bounds: Tuple[int, int, int, int]) -> np.ndarray:
    """The pixels of ``region`` inside ``bounds`` (left, top, right, bottom, inclusive)."""
    if region is None:
        return np.zeros((bounds[3] - bounds[1] + 1, bounds[2] - bounds[0] + 1), dtype=bool)
    if region.ndim == 1:
        return rasterize_rectangle(region, bounds)
    return rasterize_polygon(region, bounds)


def overlap(a: Region, b: Region, size: Optional[Tuple[int, int]] = None) -> float:
    """vot-toolkit's ``calculate_overlap``: pixel IoU inside the image of ``size`` (width, height)."""
    first, second = region_bounds(a), region_bounds(b)
    union = (min(first[0], second[0]), min(first[1], second[1]), max(first[2], second[2]), max(first[3], second[3]))
    if union[0] >= union[2] or union[1] >= union[3]:
        return 1.0  # vot-toolkit: two empty regions are identical
    if size is not None:
        union = (max(0, union[0]), max(0, union[1]), min(size[0] - 1, union[2]), min(size[1] - 1, union[3]))
    if union[0] >= union[2] or union[1] >= union[3]:
        return 0.0
    mask_a, mask_b = rasterize(a, union), rasterize(b, union)
    either = int(np.count_nonzero(mask_a | mask_b))
    return float(np.count_nonzero(mask_a & mask_b)) / either if either else 0.0


def entry_region(entry: Entry) -> Region:
    """The region of a trajectory entry (a code is empty)."""
    return None if isinstance(entry, (int, np.integer)) else entry


# --- the reset loop ------------------------------------------------------------------------------

def run_supervised(tracker, frames: Seq, regions: Seq[Region], size: Tuple[int, int],
                   read: Callable = lambda f: f, skip_initialize: int = SKIP_INITIALIZE,
                   failure_overlap: float = FAILURE_OVERLAP) -> Tuple[List[Entry], List[float]]:
    """One supervised run of ``tracker`` (``init(image, box)`` / ``update(image) -> (box, score)``)
    over ``frames`` (each passed through ``read``): the trajectory and the seconds per frame."""
    n = len(regions)
    trajectory: List[Entry] = [UNKNOWN] * n
    seconds = [0.0] * n
    frame = 0
    while frame < n:
        init_box = as_rectangle(regions[frame])
        if init_box is None or init_box[2] <= 0 or init_box[3] <= 0:
            frame += 1  # no target to start from (vot-toolkit would pass the empty region): the next frame
            continue
        tic = time.perf_counter()
        tracker.init(read(frames[frame]), tuple(float(v) for v in init_box))
        seconds[frame] = time.perf_counter() - tic
        trajectory[frame] = INITIALIZATION
        frame += 1
        while frame < n:
            tic = time.perf_counter()
            box, _score = tracker.update(read(frames[frame]))
            seconds[frame] = time.perf_counter() - tic
            box = np.asarray(box, dtype=np.float64)
            if overlap(box, regions[frame], size) <= failure_overlap:
                trajectory[frame] = FAILURE
                frame += skip_initialize
                break
            trajectory[frame] = box
            frame += 1
    return trajectory, seconds


def format_trajectory(trajectory: Seq[Entry]) -> str:
    """vot-toolkit's text trajectory: ``1``/``2``/``0`` or the region's values, one line per frame."""
    lines = []
    for entry in trajectory:
        region = entry_region(entry)
        if region is None:
            lines.append(str(int(entry)))
        else:
            lines.append(",".join(f"{v:.4f}" for v in np.asarray(region).ravel()))
    return "\n".join(lines) + "\n"


def parse_trajectory(text: str, source: str = "<trajectory>") -> List[Entry]:
    """The entries of a trajectory file (inverse of :func:`format_trajectory`)."""
    entries: List[Entry] = []
    for k, line in enumerate(text.splitlines(), start=1):
        fields = [f for f in re.split(r"[,\s]+", line.strip()) if f]
        if len(fields) == 1:
            try:
                entries.append(int(float(fields[0])))
            except ValueError:
                raise InputError(f"{source}:{k}: not a trajectory code: {line.strip()[:60]!r}") from None
            continue
        region = parse_region(line, f"{source}:{k}")
        entries.append(UNKNOWN if region is None else region)
    return entries


def trajectory_path(results_dir: Path, dataset: str, tracker: str, sequence: str, repetition: int = 1) -> Path:
    """``RESULTS/<dataset>/<tracker>/baseline/<seq>/<seq>_NNN.txt`` (vot-toolkit's layout)."""
    return Path(results_dir) / dataset / tracker / "baseline" / sequence / f"{sequence}_{repetition:03d}.txt"


# --- measures ------------------------------------------------------------------------------------

def trajectory_overlaps(trajectory: Seq[Entry], regions: Seq[Region], size) -> np.ndarray:
    """Overlap of every entry with its ground truth (a code counts as an empty region)."""
    return np.array([overlap(entry_region(e), g, size) for e, g in zip(trajectory, regions)])


def accuracy_of(trajectory: Seq[Entry], overlaps: np.ndarray, burnin: int = BURNIN) -> float:
    """vot-toolkit's ``compute_accuracy``: mean overlap over unmarked frames, ``burnin`` frames from
    each initialisation left out; 0 when no frame is left."""
    keep = np.ones(len(trajectory), dtype=bool)
    for i, entry in enumerate(trajectory):
        if entry_region(entry) is not None:
            continue
        if entry == INITIALIZATION:
            keep[i:i + burnin] = False
        else:  # unknown or failure
            keep[i] = False
    return float(np.mean(overlaps[keep])) if keep.any() else 0.0


def eao_runs(trajectory: Seq[Entry], overlaps: np.ndarray) -> List[Tuple[np.ndarray, bool]]:
    """(overlaps, finished) of every run: initialisation to failure (failure frame excluded), the
    last one to the sequence end (finished)."""
    failures = [i for i, e in enumerate(trajectory) if entry_region(e) is None and e == FAILURE]
    inits = [i for i, e in enumerate(trajectory) if entry_region(e) is None and e == INITIALIZATION]
    if not failures:
        return [(overlaps, True)]
    runs = [(overlaps[inits[k]:failures[k]], False) for k in range(len(failures))]
    if len(inits) > len(failures):
        runs.append((overlaps[inits[-1]:], True))
    return runs


def eao_curve(runs: Seq[Tuple[np.ndarray, bool]]) -> np.ndarray:
    """vot-toolkit's ``compute_eao_curve`` (float32 as there): at length j the mean over runs of
    their mean overlap over frames 1..j; failed runs count with zeros beyond their end, finished
    runs only up to their length."""
    longest = max(len(o) for o, _ in runs)
    values = np.zeros((len(runs), longest), dtype=np.float32)
    mask = np.zeros((len(runs), longest), dtype=np.float32)
    for i, (o, finished) in enumerate(runs):
        values[i, :len(o)] = o
        mask[i, :len(o) if finished else longest] = 1
    running = values.copy()
    for j in range(1, longest):
        running[:, j] = np.mean(values[:, 1:j + 1], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sum(running * mask, axis=0) / np.sum(mask, axis=0)


def eao_score(curve: np.ndarray, interval: Tuple[int, int] = EAO_INTERVAL) -> float:
    """Mean of the EAO curve over lengths ``low .. high`` (those the curve reaches)."""
    return float(np.mean(curve[interval[0]:interval[1] + 1]))


@dataclass
class SequenceResult:
    """Accuracy and failures of one sequence, averaged over its repetitions, and its EAO runs."""

    accuracy: float
    failures: float
    length: int
    runs: List[Tuple[np.ndarray, bool]]


def score_sequence(trajectories: Seq[Seq[Entry]], regions: Seq[Region], size) -> SequenceResult:
    """vot-toolkit's per-sequence AR (mean over repetitions) and the sequence's EAO runs."""
    accuracy, failures, runs = 0.0, 0.0, []
    for trajectory in trajectories:
        if len(trajectory) != len(regions):
            raise InputError(f"a trajectory of {len(trajectory)} frames for {len(regions)} ground-truth frames")
        overlaps = trajectory_overlaps(trajectory, regions, size)
        accuracy += accuracy_of(trajectory, overlaps)
        failures += sum(1 for e in trajectory if entry_region(e) is None and e == FAILURE)
        runs += eao_runs(trajectory, overlaps)
    return SequenceResult(accuracy / len(trajectories), failures / len(trajectories), len(regions), runs)


def aggregate(results: Seq[SequenceResult], interval: Tuple[int, int] = EAO_INTERVAL) -> dict:
    """Accuracy and robustness weighted by sequence length (vot-toolkit's ``AverageAccuracyRobustness``),
    total failures, and EAO over ``interval``."""
    weights = np.array([r.length for r in results], dtype=np.float64)
    accuracy = float(np.sum([r.accuracy * w for r, w in zip(results, weights)]) / weights.sum())
    robustness = float(np.sum([r.failures * w for r, w in zip(results, weights)]) / weights.sum())
    curve = eao_curve([run for r in results for run in r.runs])
    return {"accuracy": accuracy, "robustness": robustness, "failures": float(sum(r.failures for r in results)),
            "eao": eao_score(curve, interval), "eao_curve": curve}


# --- datasets, reports and the command line ------------------------------------------------------

@dataclass
class VotSequence(Sequence):
    """A sequence with its ground truth as VOT regions (polygons kept) and its image size."""

    regions: List[Region] = field(default_factory=list)
    size: Optional[Tuple[int, int]] = None


def is_vot_dataset(name: str) -> bool:
    """A VOT-format dataset (``VOT2018``, ``vot``, ...) rather than one of :data:`benchmarks.DATASETS`."""
    return name.strip().lower().startswith("vot")


def load_vot(name: str, root: Path, select: Optional[Seq[str]] = None, frames: bool = True) -> Benchmark:
    """A VOT dataset: ``ROOT/list.txt`` (or every folder with ``groundtruth.txt``), frames in
    ``ROOT/<seq>/color/`` or ``ROOT/<seq>/``, regions as VOT writes them."""
    root = Path(root)
    listing = root / "list.txt"
    names = ([n.strip() for n in listing.read_text().splitlines() if n.strip()] if listing.is_file()
             else sorted(p.parent.name for p in root.glob("*/groundtruth.txt")))
    if select:
        names = [n for n in names if n in set(select)]
    if not names:
        raise InputError(f"{name}: no sequences under {root} (expected {root}/<seq>/groundtruth.txt)")
    sequences = []
    for seq in names:
        path = root / seq / "groundtruth.txt"
        regions = read_regions(path)
        boxes = np.array([as_rectangle(r) if r is not None else np.full(4, np.nan) for r in regions])
        paths = _frame_paths(root / seq, len(regions)) if frames else []
        sequences.append(VotSequence(seq, paths, boxes, (), None, path, regions, _image_size(paths)))
    return Benchmark(name, root, sequences, "vot", {}, True)


def _frame_paths(folder: Path, n: int) -> List[Path]:
    from hift.io.frames import frames_in_order

    images = folder / "color" if (folder / "color").is_dir() else folder
    # the order hift track takes a folder's frames in: natural (2 before 10), hidden files skipped
    files = frames_in_order(images.iterdir())
    if len(files) < n:
        raise InputError(f"{folder.name}: {images} holds {len(files)} frames, the ground truth has {n}")
    return files[:n]


def _image_size(paths: Seq[Path]) -> Optional[Tuple[int, int]]:
    if not paths:
        return None
    from hift.io.frames import read_image

    image = read_image(paths[0])
    return (int(image.shape[1]), int(image.shape[0]))


def sequence_regions(sequence: Sequence) -> Tuple[List[Region], Optional[Tuple[int, int]]]:
    """The VOT regions and image size of any benchmark's sequence (NaN rows empty)."""
    if isinstance(sequence, VotSequence):
        return sequence.regions, sequence.size
    regions = [None if np.isnan(row).any() else row.astype(np.float64) for row in sequence.ground_truth]
    return regions, _image_size(sequence.frame_paths[:1])


def evaluate_vot(benchmark: Benchmark, folder: Path, names: Seq[str], interval: Tuple[int, int] = EAO_INTERVAL):
    """The ``vot`` report: accuracy, robustness, failures and EAO of each tracker's trajectories."""
    from hift.evaluation.report_data import Report, TrackerScores

    report = Report(benchmark.name, "vot", {}, len(benchmark))
    report.notes.append(f"EAO over sequence lengths {interval[0]}..{interval[1]}")
    frames = [sequence_regions(s) for s in benchmark]
    if any(size is None for _, size in frames):
        report.notes.append("no frames: overlaps not bounded by the image")
    for name in names:
        results, seconds = [], []
        for sequence, (regions, size) in zip(benchmark, frames):
            files = trajectory_files(folder / name, sequence.name)
            trajectories = [parse_trajectory(f.read_text(), str(f)) for f in files]
            results.append(score_sequence(trajectories, regions, size))
            seconds += [read_seconds(f) for f in files]
        measures = aggregate(results, interval)
        del measures["eao_curve"]
        timed = [t for t in seconds if t is not None]
        fps = sum(len(t) for t in timed) / sum(float(np.sum(t)) for t in timed) if timed and any(
            np.sum(t) > 0 for t in timed) else None
        report.trackers[name] = TrackerScores(name, None, fps, n_sequences=len(results), values=measures)
    if any(not np.isfinite(t.values["eao"]) for t in report.trackers.values()):
        report.notes.append(f"EAO undefined: no run reaches the length interval {interval[0]}..{interval[1]}")
    return report


def trajectory_files(tracker_dir: Path, sequence: str) -> List[Path]:
    """Every repetition ``<seq>_NNN.txt`` of vot-toolkit's ``<tracker>/baseline/<seq>/``."""
    folder = tracker_dir / "baseline" / sequence
    files = sorted(folder.glob(f"{sequence}_[0-9][0-9][0-9].txt")) if folder.is_dir() else []
    if not files:
        raise InputError(f"{tracker_dir.name}: no trajectory for {sequence} ({folder}/{sequence}_001.txt)")
    return files


def read_seconds(trajectory_file: Path) -> Optional[np.ndarray]:
    """Seconds per frame from ``<seq>_NNN_time.value`` beside a trajectory (None when absent or
    unusable: :func:`hift.evaluation.results.usable_times`)."""
    path = trajectory_file.with_name(trajectory_file.stem + "_time.value")
    if not path.is_file():
        return None
    from hift.evaluation.results import usable_times

    return usable_times(path)  # None, with a warning, for a time file that cannot time the run


def run_benchmark_supervised(make_tracker: Callable, benchmark: Benchmark, results_dir: Union[str, Path], name: str,
                             on_sequence: Optional[Callable[[str, int], None]] = None) -> int:
    """The supervised run (VOT's reset-based protocol) of every sequence of ``benchmark`` with a
    fresh ``make_tracker()`` each, written as vot-toolkit writes it under
    ``results_dir/<benchmark>/<name>/baseline``; ``on_sequence(sequence, failures)`` after each.
    Returns the number of frames run."""
    from hift.io.atomic import write_text_atomic
    from hift.io.frames import read_image

    frames_total = 0
    for sequence in benchmark:
        regions, size = sequence_regions(sequence)
        trajectory, seconds = run_supervised(make_tracker(), sequence.frame_paths, regions, size, read_image)
        target = trajectory_path(Path(results_dir), benchmark.name, name, sequence.name)
        write_text_atomic(target.with_name(target.stem + "_time.value"), "".join(f"{t:.6f}\n" for t in seconds))
        write_text_atomic(target, format_trajectory(trajectory))
        frames_total += len(trajectory)
        if on_sequence is not None:
            on_sequence(sequence.name, sum(1 for e in trajectory if entry_region(e) is None and e == FAILURE))
    return frames_total
