"""Training data sources behind one interface: tracks of frames with boxes.

A *source* is a list of tracks. A :class:`Track` is one target: either a sequence (video) of
frames with one box per frame, or a single image with one box. Boxes are (x, y, w, h) in pixels,
top-left corner, 0-based (the project's convention); a row of NaN means the target is absent in
that frame. Frames are read with :meth:`Source.read`, which returns BGR uint8 or ``None`` for a
file that is missing or will not decode: such files are skipped, counted in ``Source.skipped``
and logged once, never a crash.

Supported layouts (``kind`` in :class:`SourceConfig`):

- ``crop511``: the pysot crop cache, ``<root>/<video>/<frame:06d>.<track:02d>.x.jpg`` with a json
  ``{video: {track: {frame: [x1, y1, x2, y2]}}}`` of boxes in the *original* frame (pysot's
  ``train.json``), for ImageNet VID, COCO, GOT-10k, YouTube-BB (and LaSOT from ``hift prepare``).
  The crops are centred on the target at the scale where the template region s_z maps to 127
  pixels, so the box on a crop is w * 127 / s_z by h * 127 / s_z around the crop centre.
- ``got10k``: raw GOT-10k train: ``<root>/list.txt``, ``<root>/<seq>/00000001.jpg...``,
  ``groundtruth.txt``, ``absence.label`` (1 = absent).
- ``lasot``: raw LaSOT train: ``<root>/<class>/<seq>/img/00000001.jpg...``, ``groundtruth.txt``,
  ``full_occlusion.txt`` and ``out_of_view.txt`` (either flag set = absent).
- ``coco``: COCO images with an instances json (``bbox`` = [x, y, w, h]; crowd boxes skipped).
- ``sequences``: generic sequence folder ``<root>/<seq>/img/*.jpg`` + ``<root>/<seq>/groundtruth.txt``
  (``groundtruth_rect.txt`` also accepted; ``nan`` lines = absent).
- ``image_boxes``: a json list of ``{"file", "boxes": [[x, y, w, h], ...]}`` and optionally
  ``"labels"`` (one class name per box; the boxes of one class are each other's distractors), files
  relative to the json's folder or ``root``, like ``shared/data/train/images/annotations.json``.
- ``images``: images without boxes (a json list of ``{"file", ...}`` or a folder); each use draws
  a random target region.
- ``synthetic``: procedural sequences (:mod:`hift.data.synthetic`).
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional

import numpy as np

from hift.errors import FrameError, InputError
from hift.data.track import Source, Track  # noqa: F401  (the base classes, here for the sources' users)
from hift.io.frames import IMAGE_SUFFIXES, frames_in_order, is_frame_file, read_image

logger = logging.getLogger(__name__)

SourceKind = Literal["crop511", "got10k", "lasot", "coco", "sequences", "image_boxes", "images", "synthetic"]


@dataclass
class SourceConfig:
    """One data source of a training run (a YAML list item of ``DataConfig.sources``).

    ``frame_range`` and ``num_use`` are the published per-source settings: the largest frame
    distance between template and search, and how many tracks this source contributes to an epoch
    (-1: each track once; more than the number of tracks: tracks repeat). Paths may be relative to
    the directory passed to :func:`build_source` (the YAML file's folder, usually).
    """

    kind: SourceKind
    root: str = ""
    annotation: str = ""
    name: str = ""
    frame_range: int = 100
    num_use: int = -1
    split: str = ""
    crop_size: int = 511
    exemplar_size: int = 127
    context_amount: float = 0.5
    seed: int = 0
    num_sequences: int = 64
    num_frames: int = 100
    frame_height: int = 240
    frame_width: int = 320


# ----------------------------------------------------------------------------------------------
# text helpers

_SPLIT = re.compile(r"[,\s]+")


def read_box_lines(path: Path) -> np.ndarray:
    """A ground-truth text file, one box per line (comma, tab or space separated; ``nan`` allowed),
    read by :func:`hift.io.ground_truth.read_ground_truth`: boxes with w <= 0 or h <= 0 become NaN
    rows (absent). Returns (N, 4) float64."""
    from hift.io.ground_truth import read_ground_truth

    return read_ground_truth(path)


def read_flags(path: Path, count: int) -> np.ndarray:
    """0/1 flags, one per frame, separated by commas or new lines (LaSOT, GOT-10k); absent file = zeros."""
    if not path.is_file():
        return np.zeros(count, dtype=bool)
    values = [p for p in _SPLIT.split(path.read_text().strip()) if p]
    try:
        flags = np.array([float(v) for v in values]) > 0
    except ValueError:
        raise InputError(f"{path}: expected 0/1 flags") from None
    out = np.zeros(count, dtype=bool)
    out[:min(count, flags.size)] = flags[:count]
    return out


def _load_json(path: Path, what: str) -> Any:
    try:
        with open(path) as handle:
            return json.load(handle)
    except OSError as error:
        raise InputError(f"{path}: cannot read {what} ({error.strerror or error})") from None
    except json.JSONDecodeError as error:
        raise InputError(f"{path}:{error.lineno}: not valid JSON ({error.msg})") from None


def _image_files(folder: Path) -> List[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def _sequence_frames(folder: Path) -> List[Path]:
    """A sequence's frames in the order ``hift track`` and the benchmark readers take them (names
    in natural order, 2.jpg before 10.jpg; hidden files, such as macOS's ._0001.jpg, skipped), so
    frame i meets ground-truth row i; [] for a folder without frames."""
    return frames_in_order(folder.iterdir())


def _has_image(folder: Path) -> bool:
    """Whether ``folder`` holds a frame file, as :func:`hift.io.frames.is_frame_file` counts them
    (stops at the first one)."""
    try:
        with os.scandir(folder) as entries:
            return any(is_frame_file(Path(e.path)) for e in entries)
    except OSError:  # missing, or not a folder
        return False


# ----------------------------------------------------------------------------------------------
# sources


class Crop511Source(Source):
    """pysot crop cache: ``<root>/<video>/<frame>.<track>.x.jpg`` + json of original boxes.

    Only the box's width and height matter (the crop is centred on the target). pysot's own
    YouTube-BB json stores boxes normalised by the frame size; their aspect ratio is then off by the
    frame's, exactly as in pysot's training (``hift prepare ytbb`` writes pixel boxes).

    Every crop must be ``crop_size`` pixels square: the boxes are placed around its centre, so a
    crop of another size (a cache prepared with another ``--instance-size``) would give pairs at
    the wrong scale. The first crop is checked when the source is built, every crop when it is read;
    a crop of another size is an InputError, never resized.
    """

    def __init__(self, root: Path, annotation: Path, name: str = "crop511", frame_range: int = 100,
                 num_use: int = -1, crop_size: int = 511, exemplar_size: int = 127, context_amount: float = 0.5):
        super().__init__(name, frame_range, num_use)
        from hift.tracking.crop import context_size

        self.root = Path(root)
        self.crop_size = int(crop_size)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: no such crop folder")
        meta = _load_json(Path(annotation), "crop511 annotation")
        if not isinstance(meta, dict):
            raise InputError(f"{annotation}: expected {{video: {{track: {{frame: box}}}}}}")
        centre = (crop_size - 1) / 2
        self._tracks: List[tuple] = []
        for video in sorted(meta):
            for track_id in sorted(meta[video]):
                frames = meta[video][track_id]
                keys, boxes = [], []
                for frame_key in sorted((k for k in frames if str(k).isdigit()), key=int):
                    values = frames[frame_key]
                    if len(values) == 4:
                        w, h = values[2] - values[0], values[3] - values[1]
                    elif len(values) == 2:
                        w, h = values
                    else:
                        continue
                    if not (w > 0 and h > 0):
                        continue
                    scale = exemplar_size / context_size(w, h, context_amount)
                    cw, ch = w * scale, h * scale
                    keys.append(frame_key)
                    boxes.append((centre - (cw - 1) / 2, centre - (ch - 1) / 2, cw, ch))
                if keys:
                    self._tracks.append((video, str(track_id), keys, np.array(boxes, dtype=np.float64)))
        # A cache whose videos all hold one frame (COCO) is a source of single images.
        self.is_video = any(len(t[2]) > 1 for t in self._tracks)
        self._check_first_crop()

    def _check_first_crop(self, attempts: int = 5) -> None:
        """Read the first crop (of the first few tracks, should some be missing) and refuse the
        cache now, before training, when its size is not ``crop_size``."""
        for index in range(min(attempts, len(self._tracks))):
            path = self.track(index).frames[0]
            try:
                self.load(path)
            except FrameError:  # missing or undecodable: skipped when training reads it
                continue
            return

    def _wrong_size(self, path, image: np.ndarray) -> str:
        h, w = image.shape[:2]
        return (f"{path}: the crop is {w} x {h} pixels but data source {self.name!r} has crop_size "
                f"{self.crop_size} (set crop_size: {w} for this cache, or prepare one with "
                f"--instance-size {self.crop_size} into another --out)")

    def load(self, key) -> np.ndarray:
        image = read_image(key)
        if image.shape[:2] != (self.crop_size, self.crop_size):
            raise InputError(self._wrong_size(key, image))
        return image

    def __len__(self) -> int:
        return len(self._tracks)

    def track(self, index, rng=None) -> Track:
        video, track_id, keys, boxes = self._tracks[index]
        tid = f"{int(track_id):02d}" if track_id.isdigit() else track_id
        files = [str(self.root / video / f"{int(k):06d}.{tid}.x.jpg") for k in keys]
        return Track(f"{video}/{track_id}", files, boxes, np.array([int(k) for k in keys]))


class _SequenceListSource(Source):
    """Shared code of the raw sequence layouts: a list of sequence folders parsed lazily."""

    def __init__(self, name, frame_range, num_use):
        super().__init__(name, frame_range, num_use)
        self.sequences: List[Path] = []
        self._cache: Dict[int, Track] = {}

    def __len__(self):
        return len(self.sequences)

    def track(self, index, rng=None) -> Track:
        if index not in self._cache:
            if len(self._cache) > 4096:
                self._cache.clear()
            self._cache[index] = self._parse(self.sequences[index])
        return self._cache[index]

    def _parse(self, folder: Path) -> Track:  # pragma: no cover - abstract
        raise NotImplementedError

    def _require_frames(self, frame_folder, layout: str) -> None:
        """Refuse a source none of whose sequences holds a frame (``frame_folder(seq)`` is where
        its frames are): such tracks are no targets, and a folder in another layout would
        otherwise fail only when training draws its pairs. Stops at the first sequence with a
        frame, so a good source costs one folder listing."""
        if not self.sequences:
            return  # PairSampler says "no usable targets"; prepare says "no annotated targets"
        for sequence in self.sequences:
            if _has_image(frame_folder(sequence)):
                return
        raise InputError(f"data source {self.name!r} has no usable targets: none of the {len(self.sequences)} "
                         f"sequences in {self.root} holds a frame (expected {layout})")

    @staticmethod
    def _pair(folder: Path, frames: List[Path], boxes: np.ndarray) -> tuple:
        if not frames:
            logger.warning("%s: no frames (%d boxes); the sequence is not used", folder, len(boxes))
        elif len(boxes) != len(frames):
            logger.warning("%s: %d frames but %d boxes; using the first %d", folder, len(frames), len(boxes),
                           min(len(frames), len(boxes)))
        n = min(len(frames), len(boxes))
        return frames[:n], boxes[:n]


def _read_split(path: Path) -> List[str]:
    try:
        return [line.strip() for line in path.read_text().splitlines() if line.strip()]
    except OSError as error:
        raise InputError(f"{path}: cannot read sequence list ({error.strerror or error})") from None


class GOT10kSource(_SequenceListSource):
    """Raw GOT-10k train: ``list.txt`` of sequence folders with ``groundtruth.txt`` and ``absence.label``."""

    def __init__(self, root: Path, split: str = "", name: str = "got10k", frame_range: int = 50, num_use: int = -1):
        super().__init__(name, frame_range, num_use)
        self.root = Path(root)
        if not (self.root / "list.txt").is_file() and (self.root / "train" / "list.txt").is_file():
            self.root = self.root / "train"  # the GOT-10k folder itself was given
        listing = Path(split) if split else self.root / "list.txt"
        if listing.is_file():
            names = _read_split(listing)
        elif self.root.is_dir():
            names = sorted(p.name for p in self.root.iterdir() if (p / "groundtruth.txt").is_file())
        else:
            raise InputError(f"{self.root}: no such GOT-10k folder")
        self.sequences = [self.root / n for n in names]
        self._require_frames(lambda sequence: sequence,
                             "the GOT-10k layout <root>/<seq>/00000001.jpg... with <root>/<seq>/groundtruth.txt")

    def _parse(self, folder):
        boxes = read_box_lines(folder / "groundtruth.txt")
        frames = _sequence_frames(folder) if folder.is_dir() else []
        frames, boxes = self._pair(folder, frames, boxes)
        absent = read_flags(folder / "absence.label", len(boxes))
        boxes = boxes.copy()
        boxes[absent] = np.nan
        return Track(folder.name, [str(f) for f in frames], boxes, np.arange(len(frames)))


class LaSOTSource(_SequenceListSource):
    """Raw LaSOT: ``<class>/<seq>/img``, ``groundtruth.txt``, ``full_occlusion.txt``, ``out_of_view.txt``.

    ``split`` optionally names a file listing the sequences to use (e.g. the official
    ``training_set.txt``); by default every sequence found is used.
    """

    def __init__(self, root: Path, split: str = "", name: str = "lasot", frame_range: int = 100, num_use: int = -1):
        super().__init__(name, frame_range, num_use)
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: no such LaSOT folder")
        found = sorted(p.parent for p in self.root.glob("*/*/groundtruth.txt"))
        if split:
            wanted = set(_read_split(Path(split)))
            found = [p for p in found if p.name in wanted]
        self.sequences = found

    def _parse(self, folder):
        boxes = read_box_lines(folder / "groundtruth.txt")
        image_dir = folder / "img"
        frames = _sequence_frames(image_dir) if image_dir.is_dir() else []
        frames, boxes = self._pair(folder, frames, boxes)
        absent = read_flags(folder / "full_occlusion.txt", len(boxes)) | read_flags(folder / "out_of_view.txt", len(boxes))
        boxes = boxes.copy()
        boxes[absent] = np.nan
        return Track(f"{folder.parent.name}/{folder.name}", [str(f) for f in frames], boxes, np.arange(len(frames)))


class SequenceFolderSource(_SequenceListSource):
    """Generic sequences: ``<root>/<seq>/img/*`` (or frames directly in ``<seq>``) + ``groundtruth.txt``."""

    GROUNDTRUTH = ("groundtruth.txt", "groundtruth_rect.txt")

    def __init__(self, root: Path, split: str = "", name: str = "sequences", frame_range: int = 100, num_use: int = -1):
        super().__init__(name, frame_range, num_use)
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: no such sequence folder")
        found = sorted(p for p in self.root.iterdir() if p.is_dir() and any((p / g).is_file() for g in self.GROUNDTRUTH))
        if split:
            wanted = set(_read_split(Path(split)))
            found = [p for p in found if p.name in wanted]
        if not found:
            raise InputError(f"{self.root}: no sequences (<seq>/img/*.jpg with <seq>/groundtruth.txt)")
        self.sequences = found

    def _parse(self, folder):
        gt = next(folder / g for g in self.GROUNDTRUTH if (folder / g).is_file())
        boxes = read_box_lines(gt)
        image_dir = folder / "img" if (folder / "img").is_dir() else folder
        frames, boxes = self._pair(folder, _sequence_frames(image_dir), boxes)
        return Track(folder.name, [str(f) for f in frames], boxes, np.arange(len(frames)))


class _ImageTargetsSource(Source):
    is_video = False

    def __init__(self, name, num_use):
        super().__init__(name, 1, num_use)
        self._files: List[str] = []
        self._boxes = np.zeros((0, 4))
        self._classes: List[Any] = []  # per target; None where the annotation names no class
        self._by_file: Dict[str, List[int]] = {}

    def _set_targets(self, files: List[str], boxes: List[tuple], classes: List[Any]) -> None:
        self._files, self._classes = files, classes
        self._boxes = np.array(boxes, dtype=np.float64).reshape(-1, 4)
        self._by_file = {}
        for index, file in enumerate(files):
            self._by_file.setdefault(file, []).append(index)

    def __len__(self):
        return len(self._files)

    def track(self, index, rng=None) -> Track:
        return Track(f"{Path(self._files[index]).name}#{index}", [self._files[index]],
                     self._boxes[index:index + 1], np.zeros(1, dtype=np.int64))

    def distractors(self, index: int, position: int) -> np.ndarray:
        """The other targets of the same image and class (every other target of the image where
        the annotation names no class)."""
        own = self._classes[index]
        others = [j for j in self._by_file.get(self._files[index], ()) if j != index
                  and (own is None or self._classes[j] is None or self._classes[j] == own)]
        return self._boxes[others].reshape(-1, 4)


class COCOSource(_ImageTargetsSource):
    """COCO images + instances json: every non-crowd box of at least 1 x 1 pixel is a target."""

    def __init__(self, root: Path, annotation: Path, name: str = "coco", num_use: int = -1):
        super().__init__(name, num_use)
        meta = _load_json(Path(annotation), "COCO instances")
        try:
            images = {im["id"]: im["file_name"] for im in meta["images"]}
            files, boxes, classes = [], [], []
            for ann in meta["annotations"]:
                x, y, w, h = (float(v) for v in ann["bbox"])
                if ann.get("iscrowd", 0) or w < 1 or h < 1:
                    continue
                files.append(str(Path(root) / images[ann["image_id"]]))
                boxes.append((x, y, w, h))
                classes.append(ann.get("category_id"))
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"{annotation}: not a COCO instances file ({error!r})") from None
        self._set_targets(files, boxes, classes)


class ImageBoxesSource(_ImageTargetsSource):
    """A json list of ``{"file": ..., "boxes": [[x, y, w, h], ...]}``; each box is a target."""

    def __init__(self, annotation: Path, root: Optional[Path] = None, name: str = "image_boxes", num_use: int = -1):
        super().__init__(name, num_use)
        annotation = Path(annotation)
        root = Path(root) if root else annotation.parent
        entries = _load_json(annotation, "image annotations")
        files, boxes, classes = [], [], []
        for number, entry in enumerate(entries if isinstance(entries, list) else []):
            try:
                labels = entry.get("labels") or []
                for position, box in enumerate(entry["boxes"]):
                    x, y, w, h = (float(v) for v in box)
                    if w > 0 and h > 0:
                        files.append(str(root / entry["file"]))
                        boxes.append((x, y, w, h))
                        classes.append(labels[position] if position < len(labels) else None)
            except (AttributeError, KeyError, TypeError, ValueError):
                raise InputError(f"{annotation}: entry {number} is not {{'file', 'boxes': [[x,y,w,h]...]}}") from None
        if not isinstance(entries, list):
            raise InputError(f"{annotation}: expected a list of {{'file', 'boxes'}}")
        self._set_targets(files, boxes, classes)


def random_region(rng: np.random.Generator, min_area: float = 0.02, max_area: float = 0.25,
                  max_aspect: float = 3.0) -> np.ndarray:
    """A random box (x, y, w, h) as fractions of the image: area log-uniform in [min, max] of the
    image, aspect ratio (w/h in image fractions) log-uniform in [1/max_aspect, max_aspect], inside
    the image."""
    area = np.exp(rng.uniform(np.log(min_area), np.log(max_area)))
    aspect = np.exp(rng.uniform(-np.log(max_aspect), np.log(max_aspect)))
    w = min(0.95, np.sqrt(area * aspect))
    h = min(0.95, np.sqrt(area / aspect))
    x = rng.uniform(0.0, 1.0 - w)
    y = rng.uniform(0.0, 1.0 - h)
    return np.array([x, y, w, h], dtype=np.float64)


class ImagesSource(Source):
    """Images without boxes (``index.json`` list of ``{"file"}`` or a folder of images): every use
    draws a random target region (:func:`random_region`) from the sample's generator."""

    is_video = False

    def __init__(self, root: Path, annotation: str = "", name: str = "images", num_use: int = -1):
        super().__init__(name, 1, num_use)
        root = Path(root) if root else None
        if annotation:
            annotation = Path(annotation)
            entries = _load_json(annotation, "image index")
            base = root or annotation.parent
            try:
                self._files = [str(base / e["file"]) for e in entries]
            except (KeyError, TypeError):
                raise InputError(f"{annotation}: expected a list of {{'file': ...}}") from None
        elif root and root.is_dir():
            self._files = [str(p) for p in _image_files(root)]
        else:
            raise InputError(f"{root}: no such image folder")

    def __len__(self):
        return len(self._files)

    def track(self, index, rng=None) -> Track:
        rng = rng if rng is not None else np.random.default_rng(index)
        return Track(f"{Path(self._files[index]).name}", [self._files[index]], random_region(rng)[None],
                     np.zeros(1, dtype=np.int64), relative=True)


# ----------------------------------------------------------------------------------------------


def _resolve(path: str, base: Optional[Path]) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() or base is None else Path(base) / p


def build_source(cfg: SourceConfig, base_dir: Optional[Path] = None) -> Source:
    """The :class:`Source` described by ``cfg`` (relative paths are taken from ``base_dir``)."""
    name = cfg.name or cfg.kind
    root = _resolve(cfg.root, base_dir) if cfg.root else None
    annotation = _resolve(cfg.annotation, base_dir) if cfg.annotation else None
    split = str(_resolve(cfg.split, base_dir)) if cfg.split else ""
    needs_root = {"crop511", "got10k", "lasot", "coco", "sequences"}
    if cfg.kind in needs_root and root is None:
        raise InputError(f"data source {name!r} ({cfg.kind}) needs 'root'")
    if cfg.kind == "crop511":
        if annotation is None:
            annotation = root.parent / "train.json"
            if not annotation.is_file():
                raise InputError(f"data source {name!r}: no 'annotation' given and no {annotation}")
        return Crop511Source(root, annotation, name, cfg.frame_range, cfg.num_use, cfg.crop_size,
                             cfg.exemplar_size, cfg.context_amount)
    if cfg.kind == "got10k":
        return GOT10kSource(root, split, name, cfg.frame_range, cfg.num_use)
    if cfg.kind == "lasot":
        return LaSOTSource(root, split, name, cfg.frame_range, cfg.num_use)
    if cfg.kind == "sequences":
        return SequenceFolderSource(root, split, name, cfg.frame_range, cfg.num_use)
    if cfg.kind == "coco":
        if annotation is None:
            raise InputError(f"data source {name!r} (coco) needs 'annotation' (instances json)")
        return COCOSource(root, annotation, name, cfg.num_use)
    if cfg.kind == "image_boxes":
        if annotation is None:
            raise InputError(f"data source {name!r} (image_boxes) needs 'annotation'")
        return ImageBoxesSource(annotation, root, name, cfg.num_use)
    if cfg.kind == "images":
        return ImagesSource(root, str(annotation) if annotation else "", name, cfg.num_use)
    if cfg.kind == "synthetic":
        from hift.data.synthetic import SyntheticSource

        return SyntheticSource(cfg.seed, cfg.num_sequences, cfg.num_frames, (cfg.frame_height, cfg.frame_width),
                               name, cfg.frame_range, cfg.num_use)
    raise InputError(f"unknown data source kind {cfg.kind!r}")  # pragma: no cover - Literal checked
