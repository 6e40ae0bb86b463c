"""How closely a distilled student follows its teacher, measured without labels.

A student trained to copy NanoTrack v3 (:mod:`hift.training.distill`) can be scored against the
teacher itself on data neither was chosen on, so the distillation gap is measurable on any
number of held-out pairs and clips:

- **pairs** (:func:`pair_agreement`): per template/search pair, the IoU between the student's box
  and the teacher's box, each network's box taken at its own highest-scoring cell of HiFT's
  11 x 11 grid (no window, no size penalty: the networks' own answers), and the Pearson
  correlation of the two score maps over the 121 cells. The student's score is the tracker's
  (:func:`hift.tracking.scoring.combined_score`: (softmax(cls1) + cls2) / 2), the teacher's its
  foreground probability. A map with no spread (constant) correlates 0. Beside them, the mean log
  ratio of the student's best-cell width (height) to the teacher's: a student that draws boxes
  too narrow or too tall shows it there, where the IoU mixes it with every other error.
- **tracking** (:func:`tracking_agreement`): both trackers run on the same clips from the same
  first box; the teacher's boxes are the reference and the student's success AUC against them
  (``hift`` convention, :func:`hift.evaluation.conventions.score_sequence`) is the agreement. A
  student whose boxes equal the teacher's scores what the reference scored against itself.

- **size response** (:func:`size_response`): how a network's best-cell box follows the target when
  the search crop is stretched about its centre along x or along y: the slope of the mean log
  width (height) against the log stretch. 1 follows the target exactly; 0 is a box that keeps its
  size whatever the crop shows. A tracker feeds its box back as the next crop's scale, so a slope
  k < 1 multiplies a constant size error of the network by 1 / k at the tracker's steady state.
  It needs no labels, and the teacher is measured the same way.

Maps are dicts ``score`` (B, 11, 11) and ``boxes`` (B, 4, 11, 11), corner boxes (x1, y1, x2, y2)
in search-crop pixels. Crops are BGR 0..255, 127 (template) and 287 (search).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

Maps = Dict[str, torch.Tensor]
MapFunction = Callable[[torch.Tensor, torch.Tensor], Maps]


# ----------------------------------------------------------------------------------------------
# the two networks as map functions


def hift_maps(model: torch.nn.Module) -> MapFunction:
    """A HiFT network as a map function: the tracker's combined score and the decoded boxes."""
    from hift.models.grid import cell_positions, decode_distances, distances_to_boxes

    def maps(template: torch.Tensor, search: torch.Tensor) -> Maps:
        with torch.no_grad():
            out = model(template.float(), search.float())
        score = (torch.softmax(out["cls1"].float(), dim=1)[:, 1] + out["cls2"].float()[:, 0]) / 2
        loc = out["loc"].float()
        positions = torch.as_tensor(cell_positions(loc.shape[-1]), dtype=loc.dtype, device=loc.device)
        return {"score": score, "boxes": distances_to_boxes(decode_distances(loc), positions)}

    return maps


def nanotrack_v3_maps(teacher: torch.nn.Module) -> MapFunction:
    """NanoTrack v3 as a map function on HiFT's grid (cells 3..13 of its 17 x 17 output)."""
    from hift.models.grid import cell_positions, distances_to_boxes
    from hift.models.nanotrack import on_hift_grid

    def maps(template: torch.Tensor, search: torch.Tensor) -> Maps:
        with torch.no_grad():
            grid = on_hift_grid(*teacher(template.float(), search.float()))
        distances = grid["distances"]
        positions = torch.as_tensor(cell_positions(distances.shape[-1]), dtype=torch.float32, device=distances.device)
        return {"score": grid["score"][:, 0], "boxes": distances_to_boxes(distances, positions)}

    return maps


# ----------------------------------------------------------------------------------------------
# per-pair agreement


def best_cell_boxes(maps: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """(B, 4) corner box at each sample's highest-scoring cell."""
    score, boxes = maps["score"], maps["boxes"]
    flat = score.reshape(score.shape[0], -1).argmax(dim=1)
    return boxes.reshape(boxes.shape[0], 4, -1)[torch.arange(len(flat)), :, flat]


def corner_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of corner boxes (B, 4) x1, y1, x2, y2; an empty or inverted box has IoU 0."""
    width = (torch.minimum(a[:, 2], b[:, 2]) - torch.maximum(a[:, 0], b[:, 0])).clamp(min=0)
    height = (torch.minimum(a[:, 3], b[:, 3]) - torch.maximum(a[:, 1], b[:, 1])).clamp(min=0)
    inter = width * height
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    union = area_a + area_b - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(union))


def corner_sides(boxes: torch.Tensor) -> torch.Tensor:
    """(B, 2) width and height (float64) of corner boxes (B, 4) x1, y1, x2, y2."""
    return torch.stack([boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]], dim=1).double()


def log_size_ratio(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, 2) log(width_a / width_b), log(height_a / height_b) of corner boxes (B, 4); NaN where
    either box has no extent on that side."""
    sides_a, sides_b = corner_sides(a), corner_sides(b)
    usable = (sides_a > 0) & (sides_b > 0)
    ratio = sides_a.clamp(min=1e-12).log() - sides_b.clamp(min=1e-12).log()
    return torch.where(usable, ratio, torch.full_like(ratio, float("nan")))


def map_correlation(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pearson correlation per sample of two (B, H, W) maps; 0 where either map is constant."""
    a = a.reshape(a.shape[0], -1).double()
    b = b.reshape(b.shape[0], -1).double()
    a = a - a.mean(dim=1, keepdim=True)
    b = b - b.mean(dim=1, keepdim=True)
    norm = a.norm(dim=1) * b.norm(dim=1)
    return torch.where(norm > 0, (a * b).sum(dim=1) / norm.clamp(min=1e-300), torch.zeros_like(norm))


@dataclasses.dataclass
class PairAgreement:
    """Per-pair box IoU and score-map correlation of a student with its teacher."""

    iou: np.ndarray
    correlation: np.ndarray
    log_size_ratio: np.ndarray  # (pairs, 2): log(student / teacher) of the best-cell width, height

    def summary(self) -> Dict[str, float]:
        """Means and medians over the pairs, the share of pairs whose boxes overlap by more than
        0.5, and the mean log width and height ratios (over pairs where both boxes have extent)."""
        ratios = self.log_size_ratio[np.all(np.isfinite(self.log_size_ratio), axis=1)]
        return {"pairs": int(len(self.iou)), "iou_mean": float(np.mean(self.iou)),
                "iou_median": float(np.median(self.iou)), "iou_above_0.5": float(np.mean(self.iou > 0.5)),
                "correlation_mean": float(np.mean(self.correlation)),
                "correlation_median": float(np.median(self.correlation)),
                "log_width_ratio_mean": float(np.mean(ratios[:, 0])) if len(ratios) else float("nan"),
                "log_height_ratio_mean": float(np.mean(ratios[:, 1])) if len(ratios) else float("nan")}


def pair_agreement(student: MapFunction, teacher: MapFunction,
                   batches: Iterable[Tuple[torch.Tensor, torch.Tensor]],
                   teacher_cache: Optional[List[Maps]] = None) -> PairAgreement:
    """:class:`PairAgreement` of ``student`` with ``teacher`` over ``batches`` of (template, search) crops.

    ``teacher_cache``, a list, holds the teacher's maps of the batches by their order: batch i's are
    taken from it when it has them and appended to it otherwise, so several students scored on the
    same batches (the same cut, e.g. :func:`held_out_pair_batches` with one seed) run the teacher once."""
    ious: List[np.ndarray] = []
    correlations: List[np.ndarray] = []
    ratios: List[np.ndarray] = []
    for index, (template, search) in enumerate(batches):
        if teacher_cache is not None and index < len(teacher_cache):
            theirs = teacher_cache[index]
        else:
            theirs = teacher(template, search)
            if teacher_cache is not None:
                teacher_cache.append(theirs)
        mine = student(template, search)
        my_boxes, their_boxes = best_cell_boxes(mine), best_cell_boxes(theirs)
        ious.append(corner_iou(my_boxes, their_boxes).cpu().numpy())
        correlations.append(map_correlation(mine["score"], theirs["score"]).cpu().numpy())
        ratios.append(log_size_ratio(my_boxes, their_boxes).cpu().numpy())
    if not ious:
        from hift.errors import InputError

        raise InputError("pair agreement: no pairs")
    return PairAgreement(np.concatenate(ious).astype(np.float64), np.concatenate(correlations).astype(np.float64),
                         np.concatenate(ratios).astype(np.float64))


def held_out_pair_batches(root: Path, split: Path, count: int = 256, seed: int = 12345, batch_size: int = 32,
                          frame_range: int = 30) -> Iterable[Tuple[torch.Tensor, torch.Tensor]]:
    """``count`` positive pairs from the sequences of ``root`` named in ``split``, cut as training
    pairs are (the published augmentation), a function of ``seed`` only; yields (template, search)."""
    from hift.data.pairs import DataConfig, build_pair_dataset
    from hift.data.sources import SourceConfig

    source = SourceConfig(kind="sequences", name="held_out", root=str(root), split=str(split),
                          frame_range=frame_range, num_use=count)
    dataset = build_pair_dataset(DataConfig(sources=[source], samples_per_epoch=count, negative=0.0, seed=seed))
    for first in range(0, count, batch_size):
        pairs = [dataset[(0, index)] for index in range(first, min(first + batch_size, count))]
        yield (torch.from_numpy(np.stack([p["template"] for p in pairs])),
               torch.from_numpy(np.stack([p["search"] for p in pairs])))


# ----------------------------------------------------------------------------------------------
# size response

STRETCHES = (0.8, 0.9, 1.0, 1.12, 1.25)


def stretch_crops(search: torch.Tensor, factor_x: float, factor_y: float) -> torch.Tensor:
    """(B, 3, H, W) crops stretched by ``factor_x`` / ``factor_y`` about their centre pixel
    ((W - 1) / 2, (H - 1) / 2), bilinear; what comes into view from outside is each crop's mean
    colour (the tracker's padding)."""
    crops = search.float()
    mean = crops.mean(dim=(2, 3), keepdim=True)
    theta = torch.tensor([[1.0 / factor_x, 0.0, 0.0], [0.0, 1.0 / factor_y, 0.0]], dtype=crops.dtype)
    grid = torch.nn.functional.affine_grid(theta.expand(len(crops), 2, 3), list(crops.shape), align_corners=True)
    warped = torch.nn.functional.grid_sample(crops - mean, grid, mode="bilinear", padding_mode="zeros",
                                             align_corners=True)
    return warped + mean


def size_response(maps: MapFunction, batches: Iterable[Tuple[torch.Tensor, torch.Tensor]],
                  stretches: Sequence[float] = STRETCHES) -> Dict[str, float]:
    """Slopes of the mean log best-cell width and height against the log stretch of the search
    crop (:func:`stretch_crops`): ``width_follows_x`` and ``height_follows_y`` (1: the box follows
    the target), ``height_follows_x`` and ``width_follows_y`` (0: each side keeps to its own axis)."""
    sides = {(axis, f): [] for axis in "xy" for f in stretches}  # (B, 2) log (w, h) per batch
    for template, search in batches:
        log_sides = {}  # (fx, fy) -> (B, 2); the unstretched crop is shared by both axes
        for axis in "xy":
            for f in stretches:
                key = (f, 1.0) if axis == "x" else (1.0, f)
                if key not in log_sides:
                    size = corner_sides(best_cell_boxes(maps(template, stretch_crops(search, *key))))
                    log_sides[key] = size.clamp(min=1e-3).log().cpu().numpy()
                sides[(axis, f)].append(log_sides[key])
    if not sides[("x", stretches[0])]:
        from hift.errors import InputError

        raise InputError("size response: no pairs")
    log_stretch = np.log(np.asarray(stretches, dtype=np.float64))

    def slope(axis: str, side: int) -> float:
        means = [np.concatenate(sides[(axis, f)])[:, side].mean() for f in stretches]
        return float(np.polyfit(log_stretch, means, 1)[0])

    return {"width_follows_x": slope("x", 0), "height_follows_y": slope("y", 1),
            "height_follows_x": slope("x", 1), "width_follows_y": slope("y", 0)}


# ----------------------------------------------------------------------------------------------
# tracking agreement


@dataclasses.dataclass
class Clip:
    """A held-out clip: a name, its frames (BGR uint8) and the first frame's box (x, y, w, h)."""

    name: str
    frames: Sequence[np.ndarray]
    first_box: Tuple[float, float, float, float]


def track_clip(tracker, clip: Clip) -> np.ndarray:
    """(N, 4) boxes (x, y, w, h) of ``tracker`` on ``clip`` (frame 0: the first box)."""
    from hift.tracking.run import run_tracker

    run = run_tracker(tracker, enumerate(clip.frames), clip.first_box)
    if run.error is not None:
        from hift.errors import InputError

        raise InputError(f"{clip.name}: {run.error}")
    return np.asarray(run.boxes, dtype=np.float64)


def reference_agreement(student_boxes: np.ndarray, teacher_boxes: np.ndarray) -> float:
    """Success AUC of ``student_boxes`` with ``teacher_boxes`` as the ground truth (``hift`` convention)."""
    from hift.evaluation.conventions import score_sequence

    return float(score_sequence(student_boxes, teacher_boxes, convention="hift").success_auc)


def tracking_agreement(make_student: Callable[[], object], teacher_boxes: Mapping[str, np.ndarray],
                       clips: Sequence[Clip]) -> Dict[str, float]:
    """Success AUC per clip of a fresh student tracker (``make_student()``) against the teacher's
    boxes (``teacher_boxes[clip.name]``, e.g. from :func:`track_clip` with the teacher)."""
    return {clip.name: reference_agreement(track_clip(make_student(), clip), teacher_boxes[clip.name])
            for clip in clips}


def sequence_clips(root: Path, names: Sequence[str], max_frames: int = 0) -> List[Clip]:
    """Clips of the sequence folders ``root/<name>`` (their first ``max_frames`` frames; 0: all),
    each starting from its ground-truth first box."""
    from hift.data.sources import SequenceFolderSource
    from hift.errors import InputError

    source = SequenceFolderSource(Path(root), name="held_out")
    tracks = {track.name: track for track in source}
    clips = []
    for name in names:
        if name not in tracks:
            raise InputError(f"{root}: no sequence {name!r}")
        track = tracks[name]
        keys = list(track.frames) if max_frames <= 0 else list(track.frames)[:max_frames]
        frames = [source.load(key) for key in keys]
        clips.append(Clip(name, frames, tuple(float(v) for v in track.boxes[0])))
    return clips


def synthetic_clips(count: int = 8, num_frames: int = 100, seed: int = 1000) -> List[Clip]:
    """The synthetic validation clips (scene seeds ``seed`` .. ``seed + count - 1``, as
    :func:`hift.data.synthetic.write_synthetic_set` writes them), rendered in memory."""
    from hift.data.synthetic import make_sequence

    clips = []
    for k in range(count):
        frames, boxes = make_sequence(seed + k, num_frames)
        clips.append(Clip(f"synthetic_{k:03d}", list(frames), tuple(float(v) for v in boxes[0])))
    return clips
