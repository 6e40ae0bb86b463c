"""GOT-10k's measures (convention ``got10k_ao``): average overlap (AO), success rates SR@0.5 and
SR@0.75 and the 101-point success curve, as got10k 0.1.3's ``ExperimentGOT10k.report`` computes
them on the validation set:

- frame 1 (the initialisation) is left out;
- only frames with the target visible count: ``cover.label`` > 0 where the sequence folder has one
  (GOT-10k), else frames not flagged absent and with a finite ground truth (any other dataset);
- both boxes are clipped to the image (``meta_info.ini``'s ``resolution``) before the IoU, which is
  ``inter / (union + eps)`` clipped to [0, 1]; without a resolution (other datasets) no clipping;
- AO = the mean IoU and SR@t = the fraction of IoU > t over the frames of *all* sequences and
  repetitions pooled (a long sequence weighs more), success curve over ``linspace(0, 1, 101)``;
  got10k 0.1.3 reports SR only at 0.5; SR@0.75 is the same rule at 0.75 (GOT-10k's server);
- speed: the mean of 1 / t over all timed frames (t > 0, not NaN) pooled.

Results: got10k's layout ``<tracker>/<seq>/<seq>_001.txt`` (every repetition ``_NNN`` pooled) or
hift's ``<tracker>/<seq>.txt``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, List, Optional, Sequence as Seq, Tuple

import numpy as np

from hift.errors import InputError
from hift.evaluation.benchmarks import Benchmark, Sequence
from hift.evaluation.conventions import SequenceScores
from hift.evaluation.report_data import Report, TrackerScores
from hift.evaluation.results import find_time_file, read_boxes, usable_times, warn_untimed

#: got10k's overlap thresholds of the success curve.
CURVE_THRESHOLDS = np.linspace(0, 1, 101)


def clip_to_image(boxes: np.ndarray, resolution: Tuple[float, float]) -> np.ndarray:
    """got10k's ``rect_iou`` bound: x in [0, W], y in [0, H], then w in [0, W - x], h in [0, H - y]."""
    boxes = np.array(boxes, dtype=np.float64)
    width, height = resolution
    boxes[:, 0] = np.clip(boxes[:, 0], 0, width)
    boxes[:, 1] = np.clip(boxes[:, 1], 0, height)
    boxes[:, 2] = np.clip(boxes[:, 2], 0, width - boxes[:, 0])
    boxes[:, 3] = np.clip(boxes[:, 3], 0, height - boxes[:, 1])
    return boxes


def box_iou_eps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of ``[x, x+w) x [y, y+h)`` as ``inter / (union + eps)``, clipped to [0, 1] (got10k);
    0 where a box is NaN (a failed frame, as the reader's warning says)."""
    with np.errstate(invalid="ignore", over="ignore"):
        width = np.maximum(np.minimum(a[:, 0] + a[:, 2], b[:, 0] + b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0)
        height = np.maximum(np.minimum(a[:, 1] + a[:, 3], b[:, 1] + b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0)
        inter = width * height
        union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
        iou = np.clip(inter / (union + np.finfo(float).eps), 0.0, 1.0)
    # NaN passes np.maximum and np.clip and would make the pooled mean (AO) NaN
    return np.nan_to_num(iou, nan=0.0)


def sequence_ious(result: np.ndarray, ground_truth: np.ndarray, visible: np.ndarray,
                  resolution: Optional[Tuple[float, float]] = None) -> np.ndarray:
    """IoUs of the frames that count: frame 1 left out, then only ``visible`` frames."""
    result, gt = np.asarray(result, np.float64)[1:], np.asarray(ground_truth, np.float64)[1:]
    if resolution is not None:
        result, gt = clip_to_image(result, resolution), clip_to_image(gt, resolution)
    return box_iou_eps(result, gt)[np.asarray(visible, bool)[1:]]


def pooled_measures(ious: np.ndarray) -> Dict[str, float]:
    """AO, SR@0.5 and SR@0.75 of pooled IoUs (NaN when no frame counts)."""
    if len(ious) == 0:
        return {"ao": float("nan"), "sr_50": float("nan"), "sr_75": float("nan")}
    return {"ao": float(np.mean(ious)), "sr_50": float(np.mean(ious > 0.5)), "sr_75": float(np.mean(ious > 0.75))}


def success_curve(ious: np.ndarray) -> np.ndarray:
    """Fraction of pooled IoUs > t for t in ``linspace(0, 1, 101)``."""
    if len(ious) == 0:
        return np.full(len(CURVE_THRESHOLDS), np.nan)
    return np.mean(ious[:, None] > CURVE_THRESHOLDS[None, :], axis=0)


def read_meta(folder: Path) -> Tuple[Optional[np.ndarray], Optional[Tuple[float, float]]]:
    """``cover.label`` and the ``resolution`` of ``meta_info.ini`` of a GOT-10k sequence folder (None where absent)."""
    cover = None
    if (folder / "cover.label").is_file():
        try:
            cover = np.loadtxt(folder / "cover.label", ndmin=1)
        except ValueError:
            raise InputError(f"{folder / 'cover.label'}: expected one number per frame") from None
    resolution = None
    meta = folder / "meta_info.ini"
    if meta.is_file():
        found = re.search(r"^resolution:\s*\(\s*([\d.]+)\s*,\s*([\d.]+)\s*\)", meta.read_text(errors="replace"), re.M)
        if found is None:
            raise InputError(f"{meta}: no 'resolution: (W, H)' line")
        resolution = (float(found.group(1)), float(found.group(2)))
    return cover, resolution


def sequence_frames(sequence: Sequence) -> Tuple[np.ndarray, np.ndarray, Optional[Tuple[float, float]]]:
    """(ground truth as written, visible flags, resolution) of one sequence under got10k's rules."""
    gt, folder = sequence.ground_truth, None
    if sequence.annotation_path is not None:
        folder = sequence.annotation_path.parent
        if sequence.absent is not None:
            gt = read_boxes(sequence.annotation_path, warn_nan=False)
    cover, resolution = read_meta(folder) if folder is not None else (None, None)
    if cover is not None:
        if len(cover) != len(gt):
            raise InputError(f"{folder / 'cover.label'}: {len(cover)} values for {len(gt)} frames")
        return gt, cover > 0, resolution
    visible = np.all(np.isfinite(gt), axis=1)
    if sequence.absent is not None:
        visible &= ~sequence.absent
    return gt, visible, resolution


def result_files(tracker_dir: Path, name: str) -> List[Path]:
    """got10k's ``<seq>/<seq>_NNN.txt`` repetitions, else hift's ``<seq>.txt``."""
    repetitions = sorted((tracker_dir / name).glob(f"{name}_[0-9]*.txt")) if (tracker_dir / name).is_dir() else []
    repetitions = [p for p in repetitions if re.fullmatch(rf"{re.escape(name)}_\d+\.txt", p.name)]
    if repetitions:
        return repetitions
    if (tracker_dir / f"{name}.txt").is_file():
        return [tracker_dir / f"{name}.txt"]
    raise InputError(f"{tracker_dir.name}: no result for sequence {name} ({tracker_dir / name}/{name}_001.txt "
                     f"or {tracker_dir / name}.txt)")


def _time_file(files: List[Path]) -> Optional[Path]:
    """A sequence's time file: got10k's ``<seq>/<seq>_time.txt`` beside its runs, else hift's or
    got10k's ``times/`` place (:func:`hift.evaluation.results.find_time_file`); None without one."""
    for candidate in (files[0].parent / f"{files[0].parent.name}_time.txt", find_time_file(files[0])):
        if candidate is not None and candidate.is_file():
            return candidate
    return None


def _times(time_file: Path, frames: int) -> Optional[np.ndarray]:
    """The timed frames' seconds (t > 0, not NaN, as got10k keeps them) of a sequence's time file;
    None when it cannot time its result (said in a warning)."""
    times = usable_times(time_file, frames, allow_nan=True)
    return None if times is None else times[np.isfinite(times) & (times > 0)]


def score_tracker(benchmark: Benchmark, tracker_dir: Path, name: str) -> TrackerScores:
    """One tracker's AO, SR@0.5, SR@0.75, success curve and speed on ``benchmark``."""
    if not tracker_dir.is_dir():
        raise InputError(f"{name}: no results folder {tracker_dir}")
    all_ious, all_times, untimed = [], [], []
    for sequence in benchmark:
        gt, visible, resolution = sequence_frames(sequence)
        files = result_files(tracker_dir, sequence.name)
        for path in files:
            boxes = read_boxes(path)
            if len(boxes) != len(gt):
                raise InputError(f"{path}: {len(boxes)} boxes for {len(gt)} ground-truth frames (got10k needs one per frame)")
            all_ious.append(sequence_ious(boxes, gt, visible, resolution))
        time_file = _time_file(files)
        times = None if time_file is None else _times(time_file, len(gt))
        if time_file is None:
            untimed.append(files[0])
        elif times is not None:
            all_times.append(times)
    warn_untimed(untimed, len(benchmark))
    ious = np.concatenate(all_ious) if all_ious else np.zeros(0)
    times = np.concatenate(all_times) if all_times else np.zeros(0)
    fps = float(np.mean(1.0 / times)) if len(times) else None
    overall = SequenceScores(success_curve(ious), np.zeros(0), np.zeros(0), len(ious))
    return TrackerScores(name, overall, fps, n_sequences=len(benchmark), values=pooled_measures(ious))


def evaluate_ao(benchmark: Benchmark, folder: Path, names: Seq[str]) -> Report:
    """The ``got10k_ao`` report of ``names`` (tracker folders under ``folder``) on ``benchmark``."""
    report = Report(benchmark.name, "got10k_ao", {}, len(benchmark))
    if not any((s.annotation_path is not None and (s.annotation_path.parent / "meta_info.ini").is_file())
               for s in benchmark):
        report.notes.append("no meta_info.ini: boxes not clipped to the image")
    for name in names:
        report.trackers[name] = score_tracker(benchmark, folder / name, name)
    return report
