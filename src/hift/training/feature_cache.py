"""Frozen-trunk features computed once per training pair, and the dataset that serves them.

When the backbone's trunk stays frozen for a whole run, its output on a pair's crops is the same
every time the pair is seen, and on a CPU it is most of a step's time (with NanoTrack v3's trunk
and teacher: more than half). :func:`prepare_feature_cache` runs the trunk (eval mode, as the
trainer runs frozen layers) once per pair on the crops that :class:`~hift.data.pairs.PairDataset`
draws for it, and stores its three levels with the pair's labels and, when distilling, the
teacher's maps. :class:`CachedPairDataset` then serves those pairs to the trainer, which runs the
adjust layers, correlation, transformer and heads on them (:class:`TrunkFeatureModel`).

Layout of the cache folder: ``meta.json`` (what the cache was built from: the data configuration,
a hash of the trunk's and the teacher's weights, the precision and shard size) and one file per
shard of ``shard_pairs`` consecutive pairs of one data epoch, ``epoch_EEE_shard_SSSS.pt``, each
written to a temporary file and renamed, so an interrupted build keeps its finished shards and
goes on from them. A cache whose ``meta.json`` differs from the run's is refused with one line.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Dict, List, Sequence, Tuple, Union

import torch
from torch import nn

from hift.config import to_dict
from hift.errors import ConfigError
from hift.io.atomic import atomic_path, write_text_atomic
from hift.io.checkpoint import state_digest
from hift.training.distill import teacher_targets, teacher_targets_from_features
from hift.training.schedule import trainable_backbone_layers

logger = logging.getLogger(__name__)

LEVELS = 3
TEMPLATE_KEYS = tuple(f"template_level{i}" for i in range(LEVELS))
SEARCH_KEYS = tuple(f"search_level{i}" for i in range(LEVELS))
TEACHER_KEYS = ("teacher_score", "teacher_boxes")
IMAGE_KEYS = ("template", "search")
BUILD_BATCH = 64


def check_cacheable(config, model) -> None:
    """A clear :class:`~hift.errors.ConfigError` when ``config`` / ``model`` cannot use a feature
    cache: the backbone has no separate trunk, or a trunk layer trains during the run."""
    if not model.has_frozen_trunk_split:
        raise ConfigError(f"feature_cache: backbone {config.model.backbone!r} has no separate frozen trunk "
                          "(only nanotrack_v3_mobilenet offers one); set feature_cache.enabled: false")
    for epoch in range(config.epochs):
        layers = trainable_backbone_layers(config.schedule, epoch)
        if layers:
            raise ConfigError(f"feature_cache: backbone layers {layers} train from epoch {epoch}, so the trunk's "
                              "features change; a cache needs the trunk frozen for the whole run")


def cache_description(config, data_config, model, distiller) -> Dict:
    """What a cache is built from; two runs may share a cache only when these are equal.
    ``data_config``: the pairs' configuration as the run uses it (the ``hft_rl`` variant changes
    the cls2 label of ``config.data``)."""
    cache = config.feature_cache
    return {
        "format": 1,
        "data": to_dict(data_config),
        "trunk": state_digest(model.backbone.trunk),
        "teacher": state_digest(distiller.teacher) if distiller is not None else None,
        "precision": cache.precision,
        "shard_pairs": cache.shard_pairs,
    }


def cache_folder(config, out_dir: Path, base_dir: Path) -> Path:
    """``feature_cache.dir`` (relative paths from ``base_dir``), or ``<out_dir>/feature_cache``."""
    folder = config.feature_cache.dir
    if not folder:
        return Path(out_dir) / "feature_cache"
    folder = Path(folder)
    return folder if folder.is_absolute() else Path(base_dir) / folder


def shard_path(folder: Path, epoch: int, shard: int) -> Path:
    return Path(folder) / f"epoch_{epoch:03d}_shard_{shard:04d}.pt"


def _check_description(folder: Path, description: Dict) -> None:
    meta = folder / "meta.json"
    if meta.exists():
        try:
            stored = json.loads(meta.read_text())
        except (OSError, ValueError) as error:
            raise ConfigError(f"{meta}: unreadable feature cache description ({error})") from None
        if stored != description:
            differs = sorted(k for k in set(stored) | set(description) if stored.get(k) != description.get(k))
            raise ConfigError(f"{folder}: feature cache built from other {', '.join(differs)}; "
                              "delete it or set feature_cache.dir to another folder")
    else:
        write_text_atomic(meta, json.dumps(description, indent=1, sort_keys=True) + "\n")


class TrunkFeatureModel(nn.Module):
    """What the optimisation step calls on cached batches: the template's three trunk levels, then
    the search crop's, in; :meth:`~hift.models.hift.HiFT.forward_from_trunk`'s outputs out."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, *levels: torch.Tensor) -> Dict[str, torch.Tensor]:
        levels = [level.float() for level in levels]
        return self.model.forward_from_trunk(levels[:LEVELS], levels[LEVELS:])


def model_inputs(batch: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, ...]:
    """The network's inputs in ``batch``: the trunk levels of a cached batch, else the two crops."""
    if SEARCH_KEYS[0] in batch:
        return tuple(batch[k] for k in TEMPLATE_KEYS + SEARCH_KEYS)
    return batch["template"], batch["search"]


class _ShardWriter:
    """Computes one shard's trunk features (and teacher maps) batch by batch and writes it."""

    def __init__(self, trunk: nn.Module, distiller, teacher_shares_trunk: bool, device: torch.device,
                 dtype: torch.dtype):
        self.trunk, self.distiller, self.shares = trunk, distiller, teacher_shares_trunk
        self.device, self.dtype = device, dtype

    def features(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        template = batch["template"].to(self.device)
        search = batch["search"].to(self.device)
        with torch.no_grad():
            template_levels, search_levels = self.trunk(template), self.trunk(search)
        out = {k: v for k, v in batch.items() if k not in IMAGE_KEYS}
        out.update({k: v.to("cpu", self.dtype) for k, v in zip(TEMPLATE_KEYS, template_levels)})
        out.update({k: v.to("cpu", self.dtype) for k, v in zip(SEARCH_KEYS, search_levels)})
        if self.distiller is not None:
            if self.shares:
                targets = teacher_targets_from_features(self.distiller.teacher, template_levels[-1], search_levels[-1])
            else:
                targets = teacher_targets(self.distiller.teacher, template, search)
            out["teacher_score"], out["teacher_boxes"] = targets["score"].cpu(), targets["boxes"].cpu()
        return out


def _shard_batches(epoch: int, start: int, stop: int) -> List[List[Tuple[int, int]]]:
    return [[(epoch, i) for i in range(first, min(first + BUILD_BATCH, stop))] for first in range(start, stop, BUILD_BATCH)]


def _write_shard(config, dataset, writer: _ShardWriter, folder: Path, epoch: int, shard: int, bar) -> None:
    from hift.data.pairs import worker_init

    start = shard * config.feature_cache.shard_pairs
    stop = min(start + config.feature_cache.shard_pairs, len(dataset))
    loader = torch.utils.data.DataLoader(
        dataset, batch_sampler=_shard_batches(epoch, start, stop), num_workers=config.num_workers,
        worker_init_fn=worker_init if config.num_workers > 0 else None)
    parts: List[Dict[str, torch.Tensor]] = []
    for batch in loader:
        parts.append(writer.features(batch))
        if bar is not None:
            bar.update(len(batch["template"]))
    stacked = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    with atomic_path(shard_path(folder, epoch, shard)) as tmp:
        torch.save(stacked, tmp)


def build_feature_cache(config, data_config, dataset, model: nn.Module, distiller, folder: Path,
                        device: torch.device, progress: bool = True) -> Dict[str, int]:
    """Write the missing shards of ``folder`` for the run's pairs (``dataset``: its
    :class:`~hift.data.pairs.PairDataset`, built from ``data_config``; ``config`` and ``model`` as
    :func:`check_cacheable` accepts them); returns counts of shards ``built`` and ``kept`` and the ``seconds`` taken."""
    cache = config.feature_cache
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _check_description(folder, cache_description(config, data_config, model, distiller))
    pair_epochs = cache.pair_epochs or config.epochs
    per_epoch = len(dataset)
    shards = [(e, s) for e in range(pair_epochs) for s in range((per_epoch + cache.shard_pairs - 1) // cache.shard_pairs)]
    missing = [(e, s) for e, s in shards if not shard_path(folder, e, s).exists()]
    trunk = model.backbone.trunk
    was_training = trunk.training
    trunk.eval()  # frozen layers run with fixed BatchNorm statistics in training too
    shares = distiller is not None and distiller.shares_trunk(trunk)
    writer = _ShardWriter(trunk, distiller, shares, device, getattr(torch, cache.precision))
    bar = None
    if progress and missing:
        from tqdm import tqdm

        pairs = sum(min(cache.shard_pairs, per_epoch - s * cache.shard_pairs) for _, s in missing)
        bar = tqdm(total=pairs, unit="pair", desc="feature cache", dynamic_ncols=True,
                   file=sys.stderr)
    started = time.perf_counter()
    try:
        # a loader draws a seed from torch's RNG: the run's random draws stay those of an uncached run
        with torch.random.fork_rng(devices=[]):
            for epoch, shard in missing:
                _write_shard(config, dataset, writer, folder, epoch, shard, bar)
    finally:
        trunk.train(was_training)
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - started
    if missing:
        logger.info("feature cache %s: %d shards built in %.0f s, %d kept (%d data epochs x %d pairs)",
                    folder, len(missing), seconds, len(shards) - len(missing), pair_epochs, per_epoch)
    return {"built": len(missing), "kept": len(shards) - len(missing), "seconds": seconds}


class CachedPairDataset(torch.utils.data.Dataset):
    """The pairs of a feature cache, indexed like :class:`~hift.data.pairs.PairDataset` (an index of
    the current epoch or an ``(epoch, index)`` tuple); epoch e reads data epoch e mod
    ``pair_epochs``. Shards are memory-mapped on first use."""

    def __init__(self, folder: Union[str, Path], samples_per_epoch: int, pair_epochs: int, shard_pairs: int,
                 epoch: int = 0):
        self.folder = Path(folder)
        self.samples_per_epoch, self.pair_epochs, self.shard_pairs = samples_per_epoch, pair_epochs, shard_pairs
        self.epoch = epoch
        self._shards: Dict[Tuple[int, int], Dict[str, torch.Tensor]] = {}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.samples_per_epoch

    def _shard(self, epoch: int, shard: int) -> Dict[str, torch.Tensor]:
        key = (epoch, shard)
        if key not in self._shards:
            path = shard_path(self.folder, epoch, shard)
            try:
                self._shards[key] = torch.load(path, mmap=True, weights_only=True)
            except (OSError, RuntimeError) as error:
                raise ConfigError(f"{path}: feature cache shard unreadable ({error}); delete it to rebuild it") from None
        return self._shards[key]

    def __getitem__(self, item: Union[int, Sequence[int]]) -> Dict[str, torch.Tensor]:
        epoch, index = (item if isinstance(item, (tuple, list)) else (self.epoch, item))
        shard = self._shard(int(epoch) % self.pair_epochs, int(index) // self.shard_pairs)
        row = int(index) % self.shard_pairs
        return {k: v[row] for k, v in shard.items()}


def prepare_feature_cache(config, data_config, dataset, model: nn.Module, distiller, folder: Path,
                          device: torch.device, is_main: bool = True, wait=None,
                          progress: bool = True) -> CachedPairDataset:
    """Build what is missing of the cache (on the main process; ``wait`` then synchronises the
    others) and return its dataset."""
    check_cacheable(config, model)
    if is_main:
        build_feature_cache(config, data_config, dataset, model, distiller, folder, device, progress)
    if wait is not None:
        wait()
    cache = config.feature_cache
    return CachedPairDataset(folder, len(dataset), cache.pair_epochs or config.epochs, cache.shard_pairs)
