"""Build pysot-style crop511 caches from the raw layouts of VID, COCO, GOT-10k, YouTube-BB, LaSOT.

Output, as pysot's ``par_crop.py`` + ``gen_json.py`` make it and :class:`Crop511Source` reads it:

- ``<out>/crop511/<video>/<frame:06d>.<track:02d>.x.jpg``: a 511 x 511 crop around the target,
  at the scale where the template region s_z = sqrt((w + p)(h + p)), p = (w + h) / 2, becomes
  127 pixels (so the crop covers s_z * 511 / 127 source pixels), padded with the image's
  per-channel mean;
- ``<out>/train.json``: ``{video: {track: {frame: [x1, y1, x2, y2]}}}`` in original-image pixels
  (x2 = x + w), only for frames where the target is present;
- ``<out>/crop_settings.json``: what the crop files depend on (dataset, instance and exemplar
  size, context amount, JPEG quality), written before the first crop.

The crop is centred on the box centre in the tracker's convention, x + (w - 1) / 2, which lands on
pixel (511 - 1) / 2 = 255 of the crop (pysot centres on (x1 + x2) / 2 with a slightly different
pixel map; the difference is half a source pixel at most). Every file is written atomically, so an
interrupted run can simply be started again: crops already on disk are kept. A re-run into the same
``<out>`` must use the recorded crop settings (kept crops of other settings would be taken for
this run's), and it adds to ``train.json``: the videos of earlier runs stay listed, the videos of
this run get this run's boxes, so a ``limit`` run never shrinks a finished cache.

Raw layouts:

- ``vid``: ``<root>/Annotations/VID/train/<subset>/<video>/<frame>.xml`` (``trackid``, ``bndbox``)
  and ``<root>/Data/VID/train/<subset>/<video>/<frame>.JPEG`` (``<root>`` = ILSVRC2015);
- ``coco``: ``<root>/annotations/instances_<split>.json`` and ``<root>/<split>/<file>``; one
  "video" per image, one track per non-crowd object;
- ``got10k``: ``<root>/list.txt`` (or ``<root>/train/list.txt``), ``<seq>/groundtruth.txt``,
  ``<seq>/absence.label``;
- ``ytbb``: ``<root>/yt_bb_detection_train.csv`` (youtube_id, timestamp_ms, class_id, class_name,
  object_id, object_presence, xmin, xmax, ymin, ymax, normalised) and the frames that
  youtube-bb-utility writes, ``<root>/yt_bb_detection_train/<class_id>/<youtube_id>_<timestamp_ms>_<class_id>_<object_id>.jpg``;
  frame numbers are seconds (annotations come at 1 fps), as in pysot;
- ``lasot``: ``<root>/<class>/<seq>/img``, ``groundtruth.txt``, ``full_occlusion.txt``, ``out_of_view.txt``.
"""

from __future__ import annotations

import csv
import json
import logging
import multiprocessing
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from hift.data.sources import GOT10kSource, LaSOTSource, _load_json
from hift.errors import FrameError, InputError
from hift.io.atomic import write_bytes_atomic, write_text_atomic
from hift.io.frames import read_image
from hift.tracking.crop import context_size

logger = logging.getLogger(__name__)

DATASETS = ("vid", "coco", "got10k", "ytbb", "lasot")
DATASETS_WITHOUT_SPLITS = ("got10k", "lasot")
SETTINGS_FILE = "crop_settings.json"


@dataclass
class Entry:
    """One target in one image: frame number, track id, image path, box (x, y, w, h).
    ``normalized`` boxes are fractions of the image size (YouTube-BB)."""

    frame: int
    track: int
    path: str
    box: Tuple[float, float, float, float]
    normalized: bool = False


Job = Tuple[str, List[Entry]]  # (video key, entries)


def crop_for_cache(image: np.ndarray, box: Sequence[float], instance_size: int = 511, exemplar_size: int = 127,
                   context_amount: float = 0.5) -> np.ndarray:
    """The crop511 image of one target: centre x + (w - 1) / 2 onto pixel (size - 1) / 2, source side
    s_z * size / exemplar_size onto ``instance_size`` pixels, bilinear, mean padding."""
    x, y, w, h = (float(v) for v in box)
    s_x = context_size(w, h, context_amount) * instance_size / exemplar_size
    k = instance_size / s_x
    middle = (instance_size - 1) / 2
    cx, cy = x + (w - 1) / 2, y + (h - 1) / 2
    matrix = np.array([[k, 0.0, middle - k * cx], [0.0, k, middle - k * cy]])
    pad = np.array(cv2.mean(image)[:3]).astype(np.uint8)
    return cv2.warpAffine(image, matrix, (instance_size, instance_size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(float(v) for v in pad))


# ----------------------------------------------------------------------------------------------
# raw layouts -> jobs


def _xml_text(node, tag):
    found = node.find(tag)
    if found is None or found.text is None:
        raise ValueError(f"missing <{tag}>")
    return found.text


def _add_vid_frame(entries: List[Entry], xml_path: Path, image: Path) -> None:
    """Append the boxes of one ILSVRC VID annotation file (frame = its stem) to ``entries``, object
    by object; an empty box is left out, a malformed file raises (ParseError / ValueError) after
    the objects before the bad one."""
    tree = ET.parse(xml_path).getroot()
    frame = int(xml_path.stem)
    for obj in tree.findall("object"):
        box = obj.find("bndbox")
        x1, x2 = float(_xml_text(box, "xmin")), float(_xml_text(box, "xmax"))
        y1, y2 = float(_xml_text(box, "ymin")), float(_xml_text(box, "ymax"))
        track = int(_xml_text(obj, "trackid"))
        if x2 > x1 and y2 > y1:
            entries.append(Entry(frame, track, str(image), (x1, y1, x2 - x1, y2 - y1)))


def _vid_video_entries(video_dir: Path, image_dir: Path) -> List[Entry]:
    """Every box of one VID video (its annotation folder; images ``image_dir/NNNNNN.JPEG``); a
    malformed annotation file is skipped with a warning."""
    entries: List[Entry] = []
    for xml_path in sorted(video_dir.glob("*.xml")):
        try:
            _add_vid_frame(entries, xml_path, image_dir / f"{xml_path.stem}.JPEG")
        except (ET.ParseError, ValueError) as error:
            logger.warning("%s: skipped (%s)", xml_path, error)
    return entries


def jobs_vid(root: Path, splits: Sequence[str] = ("train",)) -> List[Job]:
    """One job per ILSVRC2015 VID video of ``splits`` (``Annotations/VID/<split>/...``), keyed by
    its folder (``<split>/`` in front when several splits are given)."""
    jobs = []
    for split in splits:
        ann_root = root / "Annotations" / "VID" / split
        if not ann_root.is_dir():
            raise InputError(f"{ann_root}: no such folder (expected the ILSVRC2015 layout)")
        for video_dir in sorted({p.parent for p in ann_root.glob("**/*.xml")}):
            rel = video_dir.relative_to(ann_root)
            entries = _vid_video_entries(video_dir, root / "Data" / "VID" / split / rel)
            if entries:
                jobs.append((f"{split}/{rel.as_posix()}" if len(splits) > 1 else rel.as_posix(), entries))
    return jobs


def jobs_coco(root: Path, splits: Sequence[str] = ("train2017",)) -> List[Job]:
    jobs = []
    for split in splits:
        meta = _load_json(root / "annotations" / f"instances_{split}.json", "COCO instances")
        try:
            files = {im["id"]: im["file_name"] for im in meta["images"]}
            per_image: Dict[int, List[Entry]] = {}
            for ann in meta["annotations"]:
                x, y, w, h = (float(v) for v in ann["bbox"])
                if ann.get("iscrowd", 0) or w < 1 or h < 1:
                    continue
                items = per_image.setdefault(ann["image_id"], [])
                items.append(Entry(0, len(items), str(root / split / files[ann["image_id"]]), (x, y, w, h)))
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"{root}/annotations/instances_{split}.json: not a COCO instances file ({error!r})") from None
        for image_id in sorted(per_image):
            jobs.append((f"{split}/{Path(files[image_id]).stem}", per_image[image_id]))
    return jobs


def _jobs_from_tracks(source) -> List[Job]:
    jobs = []
    for index in range(len(source)):
        track = source.track(index)
        entries = [Entry(int(track.frame_ids[p]), 0, str(track.frames[p]), tuple(float(v) for v in track.boxes[p]))
                   for p in track.visible()]
        if entries:
            jobs.append((track.name, entries))
    return jobs


def jobs_got10k(root: Path) -> List[Job]:
    return _jobs_from_tracks(GOT10kSource(root))


def jobs_lasot(root: Path) -> List[Job]:
    return _jobs_from_tracks(LaSOTSource(root))


YTBB_COLUMNS = ("youtube_id", "timestamp_ms", "class_id", "class_name", "object_id", "object_presence",
                "xmin", "xmax", "ymin", "ymax")


def jobs_ytbb(root: Path, splits: Sequence[str] = ("yt_bb_detection_train",)) -> List[Job]:
    jobs = []
    for split in splits:
        csv_path = root / f"{split}.csv"
        try:
            handle = open(csv_path, newline="")
        except OSError as error:
            raise InputError(f"{csv_path}: cannot read YouTube-BB annotations ({error.strerror or error})") from None
        videos: Dict[str, List[Entry]] = {}
        with handle:
            for number, row in enumerate(csv.reader(handle), 1):
                if len(row) < len(YTBB_COLUMNS) or row[0] == "youtube_id":
                    continue
                youtube_id, timestamp, class_id, _, object_id, presence = row[:6]
                if presence != "present":
                    continue
                try:
                    xmin, xmax, ymin, ymax = (float(v) for v in row[6:10])
                    seconds = int(timestamp) // 1000
                    track = int(object_id)
                except ValueError:
                    logger.warning("%s:%d: skipped malformed row", csv_path, number)
                    continue
                if min(xmin, xmax, ymin, ymax) < 0 or xmax <= xmin or ymax <= ymin:
                    continue
                image = root / split / class_id / f"{youtube_id}_{timestamp}_{class_id}_{object_id}.jpg"
                key = f"{split}/{class_id}/{youtube_id}"
                videos.setdefault(key, []).append(
                    Entry(seconds, track, str(image), (xmin, ymin, xmax - xmin, ymax - ymin), normalized=True))
        jobs += sorted(videos.items())
    return jobs


def _check_dataset(dataset: str, root: Path, splits: Optional[Sequence[str]]) -> None:
    if splits and dataset in DATASETS_WITHOUT_SPLITS:
        with_splits = ", ".join(d for d in DATASETS if d not in DATASETS_WITHOUT_SPLITS)
        raise InputError(f"--splits {','.join(splits)}: {dataset} has no splits (--splits applies to {with_splits})")
    if not root.exists():
        raise InputError(f"{root}: no such dataset folder")


def list_jobs(dataset: str, root: Path, splits: Optional[Sequence[str]] = None) -> List[Job]:
    """The crop jobs (one per video) of a raw dataset."""
    root = Path(root)
    _check_dataset(dataset, root, splits)
    if dataset == "vid":
        return jobs_vid(root, splits or ("train",))
    if dataset == "coco":
        return jobs_coco(root, splits or ("train2017",))
    if dataset == "got10k":
        return jobs_got10k(root)
    if dataset == "lasot":
        return jobs_lasot(root)
    if dataset == "ytbb":
        return jobs_ytbb(root, splits or ("yt_bb_detection_train",))
    raise InputError(f"unknown dataset {dataset!r} (known: {', '.join(DATASETS)})")


# ----------------------------------------------------------------------------------------------
# cropping


@dataclass
class _Settings:
    out: str
    instance_size: int
    exemplar_size: int
    context_amount: float
    quality: int

    def recorded(self, dataset: str) -> Dict:
        """What the crop files depend on, as :data:`SETTINGS_FILE` holds it."""
        return {"dataset": dataset, "instance_size": self.instance_size, "exemplar_size": self.exemplar_size,
                "context_amount": self.context_amount, "quality": self.quality}


# how a differing setting is named in the refusal: the command-line flag where there is one
_SETTING_NAMES = {"dataset": "dataset", "instance_size": "--instance-size", "exemplar_size": "exemplar_size",
                  "context_amount": "context_amount", "quality": "--quality"}


def _check_settings(out: Path, wanted: Dict) -> bool:
    """Refuse ``out`` when it holds crops of other settings than ``wanted``, or crops whose settings
    were never recorded: they would be kept as this run's. Returns whether the settings are recorded."""
    path = out / SETTINGS_FILE
    if not path.exists():
        crops = out / "crop511"
        if (out / "train.json").exists() or (crops.is_dir() and any(crops.iterdir())):
            raise InputError(f"{out}: holds a crop cache without {SETTINGS_FILE}, so its crop settings are unknown; "
                             f"prepare into another --out")
        return False
    recorded = _load_json(path, "crop settings")
    if not isinstance(recorded, dict):
        raise InputError(f"{path}: expected the crop settings of {out} (a JSON object)")
    different = [f"{_SETTING_NAMES[key]} {recorded.get(key)} (this run: {value})"
                 for key, value in wanted.items() if recorded.get(key) != value]
    if different:
        raise InputError(f"{out}: holds crops made with {', '.join(different)}; prepare into another --out "
                         f"(or delete {out} to redo its crops)")
    return True


def _existing_annotation(path: Path) -> Dict[str, Dict]:
    """The boxes an earlier run wrote to ``path`` (none when there is no such file)."""
    if not path.exists():
        return {}
    meta = _load_json(path, "crop511 annotation")
    if not isinstance(meta, dict):
        raise InputError(f"{path}: expected {{video: {{track: {{frame: box}}}}}}; prepare into another --out")
    return meta


def _crop_video(args) -> Tuple[str, Dict[str, Dict[str, List[float]]], int, int, int]:
    """Worker: crop every entry of one video. Returns (video, boxes json, written, kept, unreadable)."""
    (video, entries), settings = args
    folder = Path(settings.out) / "crop511" / video
    boxes: Dict[str, Dict[str, List[float]]] = {}
    written = kept = unreadable = 0
    cached_path, cached_image = None, None
    for entry in entries:
        target = folder / f"{entry.frame:06d}.{entry.track:02d}.x.jpg"
        box = entry.box
        need_image = not target.is_file() or entry.normalized
        if need_image:
            if entry.path != cached_path:
                try:
                    cached_image, cached_path = read_image(entry.path), entry.path
                except FrameError:
                    cached_image, cached_path = None, entry.path
            if cached_image is None:
                unreadable += 1
                continue
            if entry.normalized:
                h, w = cached_image.shape[:2]
                box = (box[0] * w, box[1] * h, box[2] * w, box[3] * h)
        if target.is_file():
            kept += 1
        else:
            crop = crop_for_cache(cached_image, box, settings.instance_size, settings.exemplar_size,
                                  settings.context_amount)
            ok, data = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, settings.quality])
            if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
                unreadable += 1
                continue
            write_bytes_atomic(target, data.tobytes())
            written += 1
        x, y, w, h = box
        boxes.setdefault(f"{entry.track:02d}", {})[f"{entry.frame:06d}"] = [x, y, x + w, y + h]
    return video, boxes, written, kept, unreadable


def _worker_init() -> None:
    # OpenCV's thread pool does not survive fork() (a forked child can hang in its first parallel
    # call); 0 makes the workers run OpenCV sequentially, the processes being the parallelism.
    cv2.setNumThreads(0)


@dataclass
class PrepareSummary:
    """``videos``: videos with boxes in this run; ``listed``: videos in ``annotation`` (this run's
    and earlier runs')."""

    videos: int
    written: int
    kept: int
    unreadable: int
    annotation: Path
    listed: int = -1

    def line(self, dataset: str) -> str:
        total = f" ({self.listed} videos)" if self.listed not in (-1, self.videos) else ""
        return (f"prepare {dataset}: {self.videos} videos, {self.written} crops written, {self.kept} already present, "
                f"{self.unreadable} unreadable images skipped -> {self.annotation}{total}")


def prepare(dataset: str, root: Path, out: Path, workers: int = 0, instance_size: int = 511,
            exemplar_size: int = 127, context_amount: float = 0.5, quality: int = 95,
            splits: Optional[Sequence[str]] = None, limit: Optional[int] = None,
            progress: bool = True) -> PrepareSummary:
    """Build ``<out>/crop511`` and ``<out>/train.json`` for ``dataset`` from its raw layout at ``root``.

    ``workers``: processes (0 = all CPUs, 1 = this process). ``limit``: only the first N videos
    (None: all). An ``out`` prepared before must have the same crop settings (else InputError);
    its ``train.json`` keeps the videos this run does not crop.
    """
    from tqdm import tqdm

    if workers < 0:
        raise InputError(f"--workers {workers}: must be at least 1 (or 0 for all CPUs)")
    if limit is not None and limit < 1:
        raise InputError(f"--limit {limit}: must be at least 1 (leave it out for every video)")
    _check_dataset(dataset, Path(root), splits)  # bad input before what the output folder holds
    out = Path(out)
    settings = _Settings(str(out), instance_size, exemplar_size, context_amount, quality)
    recorded = _check_settings(out, settings.recorded(dataset))
    annotation = out / "train.json"
    earlier = _existing_annotation(annotation)
    jobs = list_jobs(dataset, Path(root), splits)
    if limit is not None:
        jobs = jobs[:limit]
    if not jobs:
        raise InputError(f"{root}: no annotated targets found for {dataset}")
    if not recorded:  # before the first crop, so that an interrupted run's crops are accounted for
        write_text_atomic(out / SETTINGS_FILE, json.dumps(settings.recorded(dataset), indent=1, sort_keys=True) + "\n")
    workers = workers if workers > 0 else (multiprocessing.cpu_count() or 1)
    meta: Dict[str, Dict] = {}
    written = kept = unreadable = 0
    tasks = [(job, settings) for job in jobs]
    bar = tqdm(total=len(tasks), desc=f"prepare {dataset}", unit="video", disable=not progress)
    if workers == 1:
        results = map(_crop_video, tasks)
        pool = None
    else:
        pool = multiprocessing.Pool(min(workers, len(tasks)), initializer=_worker_init)
        results = pool.imap_unordered(_crop_video, tasks, chunksize=1)
    try:
        for video, boxes, n_written, n_kept, n_bad in results:
            if boxes:
                meta[video] = boxes
            written += n_written
            kept += n_kept
            unreadable += n_bad
            bar.update(1)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
            pool.join()
    merged = {**earlier, **meta}
    write_text_atomic(annotation, json.dumps({k: merged[k] for k in sorted(merged)}, sort_keys=True))
    return PrepareSummary(len(meta), written, kept, unreadable, annotation, len(merged))
