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

Unlimited pairs (``feature_cache.rolling``): the shards of a data epoch are built when the first
training epoch that reads it starts (:meth:`CachedPairDataset.set_epoch`), and the shards of data
epochs no later training epoch of the run reads are deleted then. Training epoch e reads data
epoch e mod P (P = ``pair_epochs``, 0: the run's ``epochs``), and pair i of data epoch d is a
function of (data seed, d, i) only, so with P = epochs every epoch trains on new pairs, the cache
never holds more than one data epoch, and a shard rebuilt after a stop holds what it held before:
a resumed run takes the same steps as an uninterrupted one.
"""

from __future__ import annotations

import copy
import json
import logging
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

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
    ``data_config``: the pairs' configuration as the run uses it (its cls2 label among the rest)."""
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


def data_epoch_of(epoch: int, pair_epochs: int) -> int:
    """The data epoch training epoch ``epoch`` reads: ``epoch mod pair_epochs``."""
    return int(epoch) % int(pair_epochs)


def read_again(data_epoch: int, epoch: int, pair_epochs: int, epochs: int) -> bool:
    """Whether a training epoch in [``epoch``, ``epochs``) reads data epoch ``data_epoch``."""
    first = int(epoch) + (int(data_epoch) - int(epoch)) % int(pair_epochs)
    return first < int(epochs)


def cached_data_epochs(folder: Path) -> List[int]:
    """The data epochs that have at least one shard in ``folder``, ascending."""
    return sorted({int(path.name.split("_")[1]) for path in Path(folder).glob("epoch_*_shard_*.pt")})


def drop_unread_epochs(folder: Path, epoch: int, pair_epochs: int, epochs: int) -> List[int]:
    """Delete the shards of the data epochs no training epoch in [``epoch``, ``epochs``) reads;
    returns those data epochs."""
    dropped = [d for d in cached_data_epochs(folder) if not read_again(d, epoch, pair_epochs, epochs)]
    for data_epoch in dropped:
        for path in Path(folder).glob(f"epoch_{data_epoch:03d}_shard_*.pt"):
            path.unlink(missing_ok=True)
    return dropped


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
        self.distiller, self.shares = distiller, teacher_shares_trunk
        self.device, self.dtype = device, dtype
        # On the CPU the frozen trunk runs channels-last, on a copy (the model's own weights keep
        # their layout): its depth-wise convolutions take about half the time there (64 pairs:
        # 548 ms -> 253 ms on 2 threads, outputs within 2e-6 relative of the NCHW run).
        on_cpu = torch.device(device).type == "cpu"
        self.layout = torch.channels_last if on_cpu else torch.contiguous_format
        self.trunk = copy.deepcopy(trunk).to(memory_format=self.layout) if on_cpu else trunk

    def features(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        template = batch["template"].to(self.device)
        search = batch["search"].to(self.device)
        with torch.no_grad():
            template_levels, search_levels = (self.trunk(crops.contiguous(memory_format=self.layout))
                                              for crops in (template, search))
        out = {k: v for k, v in batch.items() if k not in IMAGE_KEYS}
        # stored in the usual (NCHW-contiguous) layout, whatever layout the trunk ran in
        out.update({k: v.to("cpu", self.dtype).contiguous() for k, v in zip(TEMPLATE_KEYS, template_levels)})
        out.update({k: v.to("cpu", self.dtype).contiguous() for k, v in zip(SEARCH_KEYS, search_levels)})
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
                        device: torch.device, progress: bool = True,
                        data_epochs: Optional[Sequence[int]] = None) -> Dict[str, int]:
    """Write the missing shards of ``folder`` for the run's pairs (``dataset``: its
    :class:`~hift.data.pairs.PairDataset`, built from ``data_config``; ``config`` and ``model`` as
    :func:`check_cacheable` accepts them) of ``data_epochs`` (default: all ``pair_epochs``);
    returns counts of shards ``built`` and ``kept`` and the ``seconds`` taken."""
    cache = config.feature_cache
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _check_description(folder, cache_description(config, data_config, model, distiller))
    pair_epochs = cache.pair_epochs or config.epochs
    if data_epochs is None:
        data_epochs = range(pair_epochs)
    per_epoch = len(dataset)
    shards = [(e, s) for e in data_epochs for s in range((per_epoch + cache.shard_pairs - 1) // cache.shard_pairs)]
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
        logger.info("feature cache %s: %d shards built in %.0f s, %d kept (data epochs %s of %d, %d pairs each)",
                    folder, len(missing), seconds, len(shards) - len(missing), _span(data_epochs), pair_epochs,
                    per_epoch)
    return {"built": len(missing), "kept": len(shards) - len(missing), "seconds": seconds}


def _span(data_epochs: Sequence[int]) -> str:
    epochs = list(data_epochs)
    if not epochs:
        return "none"
    return str(epochs[0]) if len(epochs) == 1 else f"{epochs[0]}-{epochs[-1]}"


class CachedPairDataset(torch.utils.data.Dataset):
    """The pairs of a feature cache, indexed like :class:`~hift.data.pairs.PairDataset` (an index of
    the current epoch or an ``(epoch, index)`` tuple); epoch e reads data epoch e mod
    ``pair_epochs``. Shards are memory-mapped on first use; a process keeps the shards of one data
    epoch mapped (those of the data epoch it read last), so deleted shards free their disk space.
    ``prepare``: called as ``prepare(epoch)`` by :meth:`set_epoch` (a rolling cache builds the
    epoch's shards and deletes unread ones there); it is not sent to DataLoader worker processes."""

    def __init__(self, folder: Union[str, Path], samples_per_epoch: int, pair_epochs: int, shard_pairs: int,
                 epoch: int = 0, prepare: Optional[Callable[[int], None]] = None):
        self.folder = Path(folder)
        self.samples_per_epoch, self.pair_epochs, self.shard_pairs = samples_per_epoch, pair_epochs, shard_pairs
        self.epoch = epoch
        self.prepare = prepare
        self._shards: Dict[Tuple[int, int], Dict[str, torch.Tensor]] = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        state.update(prepare=None, _shards={})
        return state

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if self.prepare is not None:
            self.prepare(self.epoch)

    def __len__(self) -> int:
        return self.samples_per_epoch

    def _shard(self, epoch: int, shard: int) -> Dict[str, torch.Tensor]:
        key = (epoch, shard)
        if key not in self._shards:
            if any(old != epoch for old, _ in self._shards):  # another data epoch: unmap the last one's shards
                self._shards = {k: v for k, v in self._shards.items() if k[0] == epoch}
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
    others) and return its dataset. A rolling cache builds nothing here: its dataset builds each
    data epoch when a training epoch starts (:class:`CacheBuild`)."""
    check_cacheable(config, model)
    cache = config.feature_cache
    pair_epochs = cache.pair_epochs or config.epochs
    build = CacheBuild(config, data_config, dataset, model, distiller, folder, device, is_main, wait, progress)
    if cache.rolling:
        build.check()
        return CachedPairDataset(folder, len(dataset), pair_epochs, cache.shard_pairs, prepare=build)
    build.run(None)
    return CachedPairDataset(folder, len(dataset), pair_epochs, cache.shard_pairs)


class CacheBuild:
    """Builds a run's cache: all of it (:meth:`run` with None), or, called as ``build(e)`` when
    training epoch e of a rolling cache starts, deletes the shards no epoch from e on reads and
    builds the missing shards of data epoch e mod ``pair_epochs``. The main process writes,
    ``wait`` synchronises the others."""

    def __init__(self, config, data_config, dataset, model, distiller, folder: Path, device: torch.device,
                 is_main: bool = True, wait=None, progress: bool = True):
        self.config, self.data_config, self.dataset = config, data_config, dataset
        self.model, self.distiller, self.folder, self.device = model, distiller, Path(folder), device
        self.is_main, self.wait, self.progress = is_main, wait, progress

    def check(self) -> None:
        """Refuse a folder built from other data, trunk or teacher (written on first use)."""
        if self.is_main:
            self.folder.mkdir(parents=True, exist_ok=True)
            _check_description(self.folder, cache_description(self.config, self.data_config, self.model, self.distiller))
        self._synchronise()

    def run(self, data_epochs: Optional[Sequence[int]]) -> None:
        if self.is_main:
            build_feature_cache(self.config, self.data_config, self.dataset, self.model, self.distiller, self.folder,
                                self.device, self.progress, data_epochs)
        self._synchronise()

    def _synchronise(self) -> None:
        if self.wait is not None:
            self.wait()

    def __call__(self, epoch: int) -> None:
        pair_epochs = self.config.feature_cache.pair_epochs or self.config.epochs
        if self.is_main:
            dropped = drop_unread_epochs(self.folder, epoch, pair_epochs, self.config.epochs)
            if dropped:
                logger.info("feature cache %s: data epochs %s deleted (no later epoch reads them)", self.folder,
                            _span(dropped))
        self.run([data_epoch_of(epoch, pair_epochs)])
