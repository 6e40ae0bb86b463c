"""Training pairs: per-epoch track plan, template/search sampling, augmentation, labels; a torch
Dataset and a DDP-aware batch sampler.

One pair (``PairSampler.sample(epoch, index)``) is a dict of numpy arrays:

=============== ============== ===========================================================
key             shape, dtype   meaning
=============== ============== ===========================================================
template        (3,127,127) f4 BGR 0..255, no normalisation (the network's input)
search          (3,287,287) f4 BGR 0..255
bbox            (4,) f4        target corners (x1, y1, x2, y2) on the search crop
cls1_label      (1,11,11) f4   1 positive, 0 negative, -1 unused, -2 ignored (:mod:`labels`)
cls2_target     (1,11,11) f4   circular (or rectangle) label in [0, 1]
loc_target      (4,11,11) f4   tanh-encoded (left, right, top, bottom)
loc_weight      (1,11,11) f4   IoU-loss weight per cell
negative        () f4          1.0 for a negative pair (search shows another object)
skipped         () i8          unreadable images skipped while making this pair
=============== ============== ===========================================================

Sampling follows the published pysot/HiFT training: each epoch every source contributes
``num_use`` tracks (-1: each once; more: repeated), all shuffled together and repeated or cut to
``samples_per_epoch``; a positive pair takes a template frame at random among the frames where the
target is visible and a search frame within ``frame_range`` frames of it (frame numbers, so
absent frames do not shrink the range); with probability ``negative`` the search frame is a random
target of a random source. Template side round(s_z), search side round(s_z * 287 / 127), with
s_z = sqrt((w + p)(h + p)), p = context (w + h): the tracker's crop rule
(:mod:`hift.data.augmentation`).

Determinism: the generator of pair ``index`` of ``epoch`` is seeded with (seed, epoch, index) only;
the plan of an epoch with (seed, epoch). Which process, rank or DataLoader worker computes a pair
does not change it, so a DDP run whose ranks split each global batch
(:class:`GlobalBatchSampler`) sees exactly the pairs of a single-process run with the same
global batch.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Literal, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import torch.utils.data

from hift.data.augmentation import Augmentation
from hift.data.labels import make_targets
from hift.data.sources import Source, SourceConfig, Track, build_source
from hift.errors import HiftError, InputError
from hift.models.grid import GRID_SIZE, OFFSET, SEARCH_SIZE, STRIDE
from hift.tracking.crop import context_size

logger = logging.getLogger(__name__)


@dataclass
class TemplateAugmentConfig:
    """Template augmentation; defaults are the published ones (shift 4 px, scale 0.05, colour)."""

    shift: float = 4.0
    scale: float = 0.05
    blur: float = 0.0
    flip: float = 0.0
    color: float = 1.0


@dataclass
class SearchAugmentConfig:
    """Search augmentation; defaults are the published ones (shift 64 px, scale 0.18, blur 0.2, colour)."""

    shift: float = 64.0
    scale: float = 0.18
    blur: float = 0.2
    flip: float = 0.0
    color: float = 1.0


@dataclass
class DataConfig:
    """Training data: sources and pair sampling. Defaults are the published settings.

    ``samples_per_epoch``: pairs per epoch (published 600000); 0 = the sum of the sources'
    ``num_use``. ``negative``: probability of a negative pair (published 0.05). ``gray``:
    probability of a grayscale pair. ``cls2_label``: ``circular`` (HiFT) or ``rectangle`` (the
    "+HFT+RL" ablation). ``negative_labels``: ``background`` (a negative pair has no positive cell,
    zero cls2 and zero regression weight) or ``published`` (the released code labels a negative
    pair as if the search object were the target). ``max_tries``: attempts per pair when images
    are unreadable. ``pair_stretch`` (0 = off, not in the published training): the template and
    search windows of a pair are both stretched by (e^(a/2), e^(-a/2)) with a ~ U(-pair_stretch,
    pair_stretch), so its object appears with its log aspect (log w / h) moved by -a; the teacher
    of a distillation sees the stretched crops too. It makes the targets' aspects varied where
    the sources' are not (people are tall, cars wide).

    ``distractor_centre`` (0 = off, not in the published training): probability that a positive
    pair's search window is centred on a similar-looking object of the search frame (another box of
    the target's class in a photo, a synthetic scene's distractor; :meth:`Source.distractors`)
    instead of on the target, at the target's scale. The labels follow the target: it lies off
    centre beside the object a tracker would jump to, and a pair whose target falls off the label
    grid becomes a negative. Frames without such an object keep the usual window. DaSiamRPN's
    distractor-aware training uses such pairs to teach the target apart from its look-alikes.
    """

    sources: List[SourceConfig] = field(default_factory=list)
    samples_per_epoch: int = 600000
    negative: float = 0.05
    gray: float = 0.0
    template: TemplateAugmentConfig = field(default_factory=TemplateAugmentConfig)
    search: SearchAugmentConfig = field(default_factory=SearchAugmentConfig)
    exemplar_size: int = 127
    instance_size: int = 287
    context_amount: float = 0.5
    cls2_label: Literal["circular", "rectangle"] = "circular"
    negative_labels: Literal["background", "published"] = "background"
    seed: int = 0
    max_tries: int = 20
    pair_stretch: float = 0.0
    distractor_centre: float = 0.0


# Published per-source settings (HiFT's pysot config): frame range and tracks per epoch.
PUBLISHED_SOURCES = {
    "vid": dict(frame_range=100, num_use=100000),
    "coco": dict(frame_range=1, num_use=-1),
    "got10k": dict(frame_range=50, num_use=100000),
    "ytbb": dict(frame_range=3, num_use=-1),
}


def published_sources(root: str = "train_dataset") -> List[SourceConfig]:
    """The four published crop511 sources under ``root`` in pysot's layout
    (``vid/crop511`` + ``vid/train.json``, ``coco/crop511`` + ``coco/train2017.json``,
    ``got10k/crop511`` + ``got10k/train.json``, ``yt_bb/crop511`` + ``yt_bb/train.json``)."""
    folders = {"vid": ("vid", "train.json"), "coco": ("coco", "train2017.json"),
               "got10k": ("got10k", "train.json"), "ytbb": ("yt_bb", "train.json")}
    out = []
    for name, (folder, anno) in folders.items():
        out.append(SourceConfig(kind="crop511", name=name, root=f"{root}/{folder}/crop511",
                                annotation=f"{root}/{folder}/{anno}", **PUBLISHED_SOURCES[name]))
    return out


def pair_generator(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The generator of one pair: a function of (seed, epoch, index) only."""
    return np.random.default_rng([int(seed), int(epoch), 0, int(index)])


def choose_frames(track: Track, frame_range: int, rng: np.random.Generator) -> Tuple[int, int]:
    """(template, search) positions in ``track``: the template uniformly among the visible frames,
    the search uniformly among the visible frames whose frame number is within ``frame_range`` of
    it (the template frame included). The track must have a visible frame."""
    visible = track.visible()
    template_pos = int(visible[rng.integers(visible.size)])
    ids = track.frame_ids
    near = visible[np.abs(ids[visible] - ids[template_pos]) <= frame_range]
    return template_pos, int(near[rng.integers(near.size)])


def on_label_grid(corners: Sequence[float]) -> bool:
    """Whether the centre of a box (x1, y1, x2, y2) on the search crop lies within half a cell of
    the 11 x 11 label grid (cells at 16 j + 63): where the tracker could find it."""
    low, high = OFFSET - STRIDE / 2, OFFSET + STRIDE * (GRID_SIZE - 1) + STRIDE / 2
    x1, y1, x2, y2 = (float(c) for c in corners)
    return low <= (x1 + x2) / 2 <= high and low <= (y1 + y2) / 2 <= high


def _in_pixels(box, image: np.ndarray, relative: bool) -> np.ndarray:
    """A box (x, y, w, h) of a track in pixels of ``image``: a relative one is scaled by its size."""
    box = np.array(box, dtype=np.float64)
    if relative:
        height, width = image.shape[:2]
        box *= np.array([width, height, width, height], dtype=np.float64)
    return box


class PairSampler:
    """Makes training pairs from ``sources`` as ``cfg`` says (see the module docstring)."""

    def __init__(self, cfg: DataConfig, sources: Sequence[Source]):
        if not sources:
            raise InputError("data: no sources configured")
        empty = [s.name for s in sources if len(s) == 0]
        if empty:
            raise InputError(f"data source {empty[0]!r} has no usable targets")
        self.cfg = cfg
        self.sources = list(sources)
        self.template_aug = Augmentation(**dataclasses.asdict(cfg.template))
        self.search_aug = Augmentation(**dataclasses.asdict(cfg.search))
        self._uses = [len(s) if s.num_use is None or s.num_use < 0 else int(s.num_use) for s in self.sources]
        total = sum(self._uses)
        if total <= 0:
            raise InputError("data: every source has num_use 0, so an epoch would hold no pairs")
        self.num_samples = cfg.samples_per_epoch if cfg.samples_per_epoch > 0 else total
        if (cfg.exemplar_size, cfg.instance_size) != (127, SEARCH_SIZE):
            # the label grid (11 x 11 cells at 16 j + 63) is that of a 287 search crop
            raise InputError(f"data: exemplar/instance sizes {cfg.exemplar_size}/{cfg.instance_size} are not "
                             f"127/{SEARCH_SIZE}, the sizes the 11 x 11 label grid is defined for")
        self._plan_epoch: Optional[int] = None
        self._plan: Optional[Tuple[np.ndarray, np.ndarray]] = None
        self.unusable_tracks = 0

    def __len__(self) -> int:
        return self.num_samples

    @property
    def skipped(self) -> int:
        """Unreadable images skipped so far in this process (all sources)."""
        return sum(s.skipped for s in self.sources)

    # -- epoch plan ---------------------------------------------------------------------------

    def plan(self, epoch: int) -> Tuple[np.ndarray, np.ndarray]:
        """(source index, track index) of every pair of ``epoch``; a function of (seed, epoch)."""
        if self._plan_epoch == epoch and self._plan is not None:
            return self._plan
        rng = np.random.default_rng([int(self.cfg.seed), int(epoch), 1, 0])
        source_ids, track_ids = [], []
        for k, (source, uses) in enumerate(zip(self.sources, self._uses)):
            picks = []
            while sum(len(p) for p in picks) < uses:
                picks.append(rng.permutation(len(source)))
            picked = np.concatenate(picks)[:uses] if picks else np.zeros(0, dtype=np.int64)
            track_ids.append(picked)
            source_ids.append(np.full(len(picked), k, dtype=np.int64))
        sources = np.concatenate(source_ids)
        tracks = np.concatenate(track_ids)
        order = []
        while sum(len(o) for o in order) < self.num_samples:
            order.append(rng.permutation(len(sources)))
        order = np.concatenate(order)[:self.num_samples]
        self._plan = (sources[order], tracks[order])
        self._plan_epoch = epoch
        return self._plan

    # -- one pair -----------------------------------------------------------------------------

    def _random_target(self, rng: np.random.Generator):
        source = self.sources[int(rng.integers(len(self.sources)))]
        track = source.track(int(rng.integers(len(source))), rng)
        visible = track.visible()
        if visible.size == 0:
            return source, track, None
        return source, track, int(visible[rng.integers(visible.size)])

    def _read(self, source: Source, track: Track, position: int):
        image = source.read(track.frames[position])
        if image is None:
            return None, None
        return image, _in_pixels(track.boxes[position], image, track.relative)

    def sample(self, epoch: int, index: int) -> Dict[str, np.ndarray]:
        """Pair ``index`` of ``epoch`` (index wraps around the epoch length)."""
        cfg = self.cfg
        index = int(index) % self.num_samples
        rng = pair_generator(cfg.seed, epoch, index)
        plan_sources, plan_tracks = self.plan(epoch)
        source = self.sources[int(plan_sources[index])]
        track_index = int(plan_tracks[index])
        gray = bool(cfg.gray and cfg.gray > rng.random())
        negative = bool(cfg.negative and cfg.negative > rng.random())
        skipped_before = self.skipped
        for attempt in range(max(1, cfg.max_tries)):
            if attempt:  # replace an unusable pick by another track of the same source
                track_index = int(rng.integers(len(source)))
            track = source.track(track_index, rng)
            visible = track.visible()
            if visible.size == 0:
                self.unusable_tracks += 1
                continue
            template_pos, search_pos = choose_frames(track, source.frame_range, rng)
            search_source, search_track = source, track
            if negative:
                search_source, search_track, search_pos = self._random_target(rng)
                if search_pos is None:
                    continue
            template_image, template_box = self._read(source, track, template_pos)
            if template_image is None:
                continue
            if search_track is track and search_pos == template_pos:
                search_image, search_box = template_image, template_box
            else:
                search_image, search_box = self._read(search_source, search_track, search_pos)
                if search_image is None:
                    continue
            centre = None
            if not negative and cfg.distractor_centre and cfg.distractor_centre > rng.random():
                centre = self._distractor_centre(source, track_index, track, search_pos, search_image, rng)
            return self._make_pair(template_image, template_box, search_image, search_box, rng, gray, negative,
                                   self.skipped - skipped_before, centre)
        where = f"source {source.name!r} track {track_index}"
        raise HiftError(f"data: no readable pair after {cfg.max_tries} tries ({where}; "
                        f"{self.skipped - skipped_before} unreadable images)")

    @staticmethod
    def _distractor_centre(source: Source, track_index: int, track: Track, position: int, image: np.ndarray,
                           rng: np.random.Generator) -> Optional[Tuple[float, float]]:
        """The centre (x, y) of one of the search frame's look-alikes of the target, or None."""
        boxes = np.asarray(source.distractors(track_index, position), dtype=np.float64).reshape(-1, 4)
        boxes = boxes[np.isfinite(boxes).all(axis=1) & (boxes[:, 2] > 0) & (boxes[:, 3] > 0)]
        if not len(boxes):
            return None
        x, y, w, h = _in_pixels(boxes[rng.integers(len(boxes))], image, track.relative)
        return (x + (w - 1) / 2, y + (h - 1) / 2)

    def _crop(self, aug: Augmentation, image, box, output_size: int, side_factor: float, rng, gray,
              stretch=(1.0, 1.0), centre=None):
        _, _, w, h = box
        s_z = context_size(w, h, self.cfg.context_amount)
        side = max(1, int(round(s_z * side_factor)))
        pad = np.array(cv2.mean(image)[:3], dtype=np.float64)
        return aug(image, box, side, output_size, pad, rng, gray=gray, stretch=stretch, center=centre)

    def _make_pair(self, template_image, template_box, search_image, search_box, rng, gray, negative, skipped,
                   search_centre=None):
        cfg = self.cfg
        stretch = (1.0, 1.0)
        if cfg.pair_stretch:
            half = 0.5 * (rng.random() * 2 - 1) * cfg.pair_stretch
            stretch = (math.exp(half), math.exp(-half))
        template, _ = self._crop(self.template_aug, template_image, template_box, cfg.exemplar_size, 1.0, rng, gray,
                                 stretch)
        search, bbox = self._crop(self.search_aug, search_image, search_box, cfg.instance_size,
                                  cfg.instance_size / cfg.exemplar_size, rng, gray, stretch, search_centre)
        if search_centre is not None and not on_label_grid(bbox):
            negative = True
        label_negative = negative and cfg.negative_labels == "background"
        targets = make_targets(bbox, rng, negative=label_negative, cls2_label=cfg.cls2_label)
        pair = {
            "template": np.ascontiguousarray(template.transpose(2, 0, 1), dtype=np.float32),
            "search": np.ascontiguousarray(search.transpose(2, 0, 1), dtype=np.float32),
            "bbox": bbox.astype(np.float32),
        }
        pair.update(targets)
        pair["negative"] = np.array(1.0 if negative else 0.0, dtype=np.float32)
        pair["skipped"] = np.array(skipped, dtype=np.int64)
        return pair


# ----------------------------------------------------------------------------------------------
# torch wrappers


class PairDataset(torch.utils.data.Dataset):
    """Map-style dataset of pairs. An item is an index of the current epoch (``set_epoch``) or an
    explicit ``(epoch, index)`` tuple, as :class:`GlobalBatchSampler` yields them (so DataLoader
    workers never need to be told the epoch)."""

    def __init__(self, sampler: PairSampler, epoch: int = 0):
        self.sampler = sampler
        self.epoch = epoch

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.sampler)

    def __getitem__(self, item: Union[int, Tuple[int, int]]) -> Dict[str, np.ndarray]:
        if isinstance(item, (tuple, list)):
            epoch, index = item
        else:
            epoch, index = self.epoch, item
        return self.sampler.sample(int(epoch), int(index))


class GlobalBatchSampler(torch.utils.data.Sampler):
    """Batches of ``(epoch, index)`` for one rank: global batch b is pairs
    [b * B, (b + 1) * B) of the epoch, and rank r takes the r-th of ``world_size`` equal
    consecutive slices. Concatenating the ranks' batches in rank order gives the single-process
    batch, so the optimisation step sees the same global batch whatever the number of processes.

    ``global_batch_size`` must be a multiple of ``world_size`` (published: 220 = 2 x 110).
    Incomplete last global batches are dropped. ``start_batch`` resumes inside an epoch.
    """

    def __init__(self, num_samples: int, global_batch_size: int, rank: int = 0, world_size: int = 1,
                 epoch: int = 0, start_batch: int = 0):
        if global_batch_size <= 0 or global_batch_size % world_size:
            raise InputError(f"global batch size {global_batch_size} is not a positive multiple of "
                             f"the world size {world_size}")
        if not 0 <= rank < world_size:
            raise InputError(f"rank {rank} outside 0..{world_size - 1}")
        self.num_samples = int(num_samples)
        self.global_batch_size = int(global_batch_size)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.epoch = int(epoch)
        self.start_batch = int(start_batch)

    @property
    def local_batch_size(self) -> int:
        return self.global_batch_size // self.world_size

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch = int(epoch)
        self.start_batch = int(start_batch)

    def __len__(self) -> int:
        return max(0, self.num_samples // self.global_batch_size - self.start_batch)

    def __iter__(self) -> Iterator[List[Tuple[int, int]]]:
        local = self.local_batch_size
        for batch in range(self.start_batch, self.num_samples // self.global_batch_size):
            first = batch * self.global_batch_size + self.rank * local
            yield [(self.epoch, first + k) for k in range(local)]


def worker_init(worker_id: int) -> None:
    """DataLoader worker set-up: sequential OpenCV and one torch thread per worker (the workers are
    the parallelism). Needed, not only faster: OpenCV's thread pool does not survive ``fork``, and a
    forked worker whose parent already ran a parallel OpenCV call hangs in its first one.

    Nothing random is seeded here: every pair seeds its own generator from (seed, epoch, index).
    """
    cv2.setNumThreads(0)
    torch.set_num_threads(1)


def make_loader(dataset: PairDataset, batch_sampler: GlobalBatchSampler, num_workers: int = 0,
                pin_memory: bool = False) -> torch.utils.data.DataLoader:
    """A DataLoader over ``dataset`` with ``batch_sampler``; batches are dicts of tensors."""
    return torch.utils.data.DataLoader(
        dataset, batch_sampler=batch_sampler, num_workers=num_workers, pin_memory=pin_memory,
        worker_init_fn=worker_init if num_workers > 0 else None, persistent_workers=num_workers > 0)


def build_sources(cfg: DataConfig, base_dir: Optional[Path] = None) -> List[Source]:
    """The :class:`Source` of every entry of ``cfg.sources``."""
    return [build_source(item, base_dir) for item in cfg.sources]


def build_pair_dataset(cfg: DataConfig, base_dir: Optional[Path] = None, epoch: int = 0) -> PairDataset:
    """The training dataset described by ``cfg`` (paths relative to ``base_dir``)."""
    sampler = PairSampler(cfg, build_sources(cfg, base_dir))
    for source in sampler.sources:
        logger.info("data: %s, frame range %d, %s per epoch", source.describe(), source.frame_range,
                    "all" if source.num_use < 0 else source.num_use)
    return PairDataset(sampler, epoch)


# ----------------------------------------------------------------------------------------------
# throughput measurement: python -m hift.data.pairs --bench --data-root DATA/train


def _bench_config(data_root: Path, seed: int) -> DataConfig:
    sources = []
    if (data_root / "images" / "annotations.json").is_file():
        sources.append(SourceConfig(kind="image_boxes", name="images", annotation=str(data_root / "images/annotations.json")))
    if (data_root / "imagenet_sample" / "index.json").is_file():
        sources.append(SourceConfig(kind="images", name="imagenet_sample", annotation=str(data_root / "imagenet_sample/index.json")))
    if (data_root / "sequences").is_dir():
        sources.append(SourceConfig(kind="sequences", name="sequences", root=str(data_root / "sequences"),
                                    frame_range=100, num_use=200))
    sources.append(SourceConfig(kind="synthetic", name="synthetic", num_sequences=64, num_frames=100, num_use=200))
    return DataConfig(sources=sources, samples_per_epoch=100000, seed=seed)


def bench(data_root: Path, pairs: int, workers: Sequence[int], batch_size: int, seed: int = 0) -> List[Tuple[int, float]]:
    cfg = _bench_config(data_root, seed)
    dataset = build_pair_dataset(cfg)
    results = []
    for num_workers in workers:
        sampler = GlobalBatchSampler(len(dataset), batch_size, epoch=num_workers + 1)
        loader = make_loader(dataset, sampler, num_workers)
        iterator = iter(loader)
        next(iterator)  # start-up (worker spawn, first scenes) is not throughput
        count, start = 0, time.perf_counter()
        while count < pairs:
            batch = next(iterator)
            count += batch["search"].shape[0]
        elapsed = time.perf_counter() - start
        results.append((num_workers, count / elapsed))
        del iterator, loader
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hift.data.pairs", description="data pipeline tools")
    parser.add_argument("--bench", action="store_true", help="measure pairs/s of the data pipeline alone")
    parser.add_argument("--data-root", type=Path, help="the training data folder: images/annotations.json, "
                        "imagenet_sample/index.json and sequences/, each used where present (required with --bench)")
    parser.add_argument("--pairs", type=int, default=512, help="pairs to time per setting")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2], help="DataLoader worker counts")
    parser.add_argument("--batch-size", type=int, default=16)
    args = parser.parse_args(argv)
    if not args.bench:
        parser.print_help()
        return 2
    root = args.data_root
    if root is None or not root.is_dir():
        problem = "not given" if root is None else f"{root} is not a folder"
        print(f"python -m hift.data.pairs: --data-root: {problem}", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    for num_workers, rate in bench(root, args.pairs, args.workers, args.batch_size):
        label = "main process" if num_workers == 0 else f"{num_workers} workers"
        print(f"data pipeline: {rate:.1f} pairs/s ({label}, batch {args.batch_size}, {args.pairs} pairs, "
              f"sources under {root} + synthetic)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
