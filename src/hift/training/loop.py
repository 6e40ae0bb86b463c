"""The training loop: steps, checkpoints, exact resume, validation, logs.

A :class:`Trainer` owns the model, the optimizer, the epoch schedule, the data loader and the
output folder ``out_dir``::

    out_dir/config.yaml        the resolved configuration of the run
    out_dir/train_log.csv      one row every ``log.every_steps`` steps (loss terms, lr, pairs/s,
                               skipped images and steps)
    out_dir/validation.csv     one row per validation (epoch, step, success AUC, best so far)
    out_dir/checkpoints/latest.pt     every ``checkpoint.every_steps`` steps and each epoch end
    out_dir/checkpoints/epoch_NNN.pt  after epoch NNN (1-based count of finished epochs)
    out_dir/checkpoints/best.pt       the model with the best validation AUC
    out_dir/tensorboard/       TensorBoard events (when tensorboard is importable)

Checkpoints are written atomically (:func:`hift.io.checkpoint.save_checkpoint`) and are
self-describing model files (``hift track --weights out/checkpoints/best.pt`` works) that also
hold the training state: optimizer (momentum), schedule, AMP scaler, the RNG states of python,
numpy and torch of every rank, the step, the epoch and the position in the epoch (the next global
batch). :meth:`Trainer.resume` restores all of it, so a resumed run computes the same next steps
as an uninterrupted one: the data pairs are functions of (data seed, epoch, index) and the sampler
restarts at the saved batch, and the DataLoader is created without touching the global RNG.

Validation is one-pass evaluation (OPE) of the tracker on a small sequence set (by default a
fixed synthetic set), scored by success AUC in the ``hift`` convention of ``hift eval``.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import logging
import math
import random
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from hift.config import to_dict
from hift.errors import CheckpointError, ConfigError
from hift.io.atomic import remove_stale_temporaries, write_text_atomic
from hift.io.checkpoint import read_checkpoint, save_checkpoint, split_checkpoint, load_state_strict
from hift.models.hift import build_model
from hift.training.config import TrainConfig, config_to_yaml
from hift.training.distributed import (
    DistributedContext, all_reduce_mean, all_reduce_sum, barrier, broadcast_object, init_distributed,
    seed_everything, wrap_model,
)
from hift.training.feature_cache import TrunkFeatureModel, cache_folder, model_inputs, prepare_feature_cache
from hift.training.loss import LossSemantics, LossWeights, hift_loss
from hift.training.schedule import (
    EpochSchedule, add_weight_decay, build_optimizer, format_schedule, keep_search_pass_statistics,
    set_backbone_trainable, set_learning_rate, set_train_mode,
)

logger = logging.getLogger(__name__)

LOSS_KEYS = ("total", "cls1", "cls2", "iou")
STATE_KIND = "hift-training-state"


# ----------------------------------------------------------------------------------------------
# validation metric

def success_auc(predicted: np.ndarray, ground_truth: np.ndarray) -> float:
    """Success AUC of one sequence as ``hift eval`` scores it by default (the ``hift`` convention:
    every frame is in the denominator, a frame without a valid ground-truth box fails every
    threshold, the first frame counts), computed by :mod:`hift.evaluation.conventions` itself.

    That module is pure numpy and imports nothing above ``hift.errors``: it is imported here, in
    the one place training needs a benchmark score, so that ``best.pt`` is chosen by the number
    ``hift eval`` would report rather than by a look-alike.
    """
    from hift.evaluation.conventions import score_sequence

    return score_sequence(predicted, ground_truth, convention="hift").success_auc


class SequenceValidator:
    """OPE of the HiFT tracker on a fixed sequence set; ``validator(model, device)`` -> mean success AUC.

    The set (:class:`hift.training.config.ValidationConfig`) is a fixed synthetic one by default,
    otherwise a sequence folder. Frames of synthetic sequences are rendered once and kept in memory.
    """

    def __init__(self, config, base_dir: Optional[Path] = None):
        self.config = config
        self.base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
        self._sequences: Optional[List[Tuple[str, object, np.ndarray]]] = None

    def sequences(self):
        """List of (name, frames, ground truth (N, 4)); frames are arrays or a (source, keys) pair."""
        if self._sequences is not None:
            return self._sequences
        cfg = self.config
        out = []
        if not cfg.root:
            from hift.data.synthetic import make_sequence

            for k in range(max(1, cfg.sequences)):
                frames, boxes = make_sequence(cfg.seed + k, max(2, cfg.frames), (cfg.frame_height, cfg.frame_width))
                out.append((f"synthetic_{k:03d}", list(frames), np.asarray(boxes, dtype=np.float64)))
        else:
            from hift.data.sources import SequenceFolderSource

            root = Path(cfg.root).expanduser()
            root = root if root.is_absolute() else self.base_dir / root
            source = SequenceFolderSource(root, name="validation")
            count = len(source) if cfg.sequences <= 0 else min(cfg.sequences, len(source))
            for index in range(count):
                track = source.track(index)
                n = len(track) if cfg.frames <= 0 else min(cfg.frames, len(track))
                out.append((track.name, (source, list(track.frames[:n])), np.asarray(track.boxes[:n], dtype=np.float64)))
        self._sequences = out
        return out

    @staticmethod
    def _frames(frames):
        if isinstance(frames, tuple):
            source, keys = frames
            for index, key in enumerate(keys):
                image = source.read(key)
                if image is None:
                    from hift.errors import FrameError

                    yield index, FrameError(f"{key}: unreadable frame", index)
                else:
                    yield index, image
        else:
            yield from enumerate(frames)

    def __call__(self, model: torch.nn.Module, device: torch.device) -> float:
        from hift.tracking.run import run_tracker
        from hift.tracking.tracker import HiFTTracker

        scores = []
        for name, frames, gt in self.sequences():
            valid = np.flatnonzero(np.isfinite(gt).all(axis=1) & (gt[:, 2] > 0) & (gt[:, 3] > 0))
            if valid.size == 0 or valid[0] != 0:
                continue  # OPE starts from a visible first frame
            tracker = HiFTTracker(model, device=str(device))
            run = run_tracker(tracker, self._frames(frames), gt[0], skip_bad_frames=True)
            predicted = np.asarray(run.boxes, dtype=np.float64)
            if len(predicted) < len(gt):  # a run stopped early: missing frames count as failures
                predicted = np.vstack([predicted, np.zeros((len(gt) - len(predicted), 4))])
            scores.append(success_auc(predicted, gt))
        return float(np.nanmean(scores)) if scores else float("nan")


# ----------------------------------------------------------------------------------------------
# RNG state


def rng_state() -> Dict:
    """python, numpy and torch (CPU and CUDA) generator states as plain data and tensors."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": [version, list(internal), gauss],
        "numpy": [kind, torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Dict) -> None:
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(v) for v in internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.int64).astype(np.uint32), int(pos), int(has_gauss), float(cached)))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _gather_objects(value, context: DistributedContext) -> list:
    if not context.is_distributed:
        return [value]
    import torch.distributed as dist

    out = [None] * context.world_size
    dist.all_gather_object(out, value)
    return out


# ----------------------------------------------------------------------------------------------
# logs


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
    import io

    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=fields, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(kept)
    write_text_atomic(path, text.getvalue())
    return len(rows) - len(kept)


def _tensorboard_writer(folder: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed (or broken): the CSV log is enough
        return None
    return SummaryWriter(str(folder))


# ----------------------------------------------------------------------------------------------
# initial weights


def _resolve(path: str, base_dir: Path) -> Path:
    p = Path(path).expanduser()
    return p if p.is_absolute() else base_dir / p


def load_initial_weights(model: torch.nn.Module, init_weights: str = "", init_backbone: str = "",
                         base_dir: Path = Path(".")) -> None:
    """Initialise ``model`` from a whole-model checkpoint and/or backbone-only weights (strict)."""
    if init_weights:
        path = _resolve(init_weights, base_dir)
        state, config, released = split_checkpoint(read_checkpoint(path), path)
        load_state_strict(model, state, path, released)
    if init_backbone:
        from hift.models.layout import strip_module_prefix

        path = _resolve(init_backbone, base_dir)
        data = read_checkpoint(path)
        state = data["state_dict"] if isinstance(data.get("state_dict"), dict) else data
        state = strip_module_prefix(state)
        if any(k.startswith("backbone.") for k in state):
            state = {k[len("backbone."):]: v for k, v in state.items() if k.startswith("backbone.")}
        state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()
                 if isinstance(v, torch.Tensor)}
        load_state_strict(model.backbone, state, path)


def initialise_box_output(model: torch.nn.Module, distance: float, weight_std: float = 1e-3) -> None:
    """Start the regression output at a valid box of ``distance`` pixels on each side of every cell
    (bias tanh(distance / 143), weights N(0, weight_std)); see ``TrainConfig.box_init_distance``."""
    from hift.models.grid import LOC_SCALE

    conv = model.head.box_output
    with torch.no_grad():
        torch.nn.init.normal_(conv.weight, std=weight_std)
        conv.bias.fill_(math.tanh(distance / LOC_SCALE))


# ----------------------------------------------------------------------------------------------
# trainer


def _split(batch: Dict[str, torch.Tensor], parts: int) -> List[Dict[str, torch.Tensor]]:
    if parts == 1:
        return [batch]
    size = next(iter(batch.values())).shape[0]
    if size % parts:
        raise ConfigError(f"local batch of {size} pairs does not split into {parts} micro-batches")
    step = size // parts
    return [{k: v[i * step:(i + 1) * step] for k, v in batch.items()} for i in range(parts)]


@dataclasses.dataclass
class _RunMeter:
    """What one call of :meth:`Trainer.train` measures: its start, the pairs/s rate (a running
    average over steps), the last step's values and whether it was stopped."""

    start_step: int
    start_time: float = dataclasses.field(default_factory=time.perf_counter)
    tick: float = 0.0
    rate: float = float("nan")
    last: Dict[str, float] = dataclasses.field(default_factory=dict)
    stopped: bool = False

    def record(self, losses: Dict[str, float], lr: float, batch_size: int) -> Dict[str, float]:
        """The values of the step that just ended (losses, ``lr``, ``pairs_per_s``)."""
        now = time.perf_counter()
        step_rate = batch_size / max(now - self.tick, 1e-9)
        self.tick = now
        self.rate = step_rate if not math.isfinite(self.rate) else 0.9 * self.rate + 0.1 * step_rate
        self.last = {**losses, "lr": lr, "pairs_per_s": self.rate}
        return self.last


class Trainer:
    """Trains one HiFT model as ``config`` says; see the module docstring for the files it writes.

    ``dataset``: a :class:`hift.data.pairs.PairDataset` (default: built from ``config.data``, paths
    relative to ``base_dir``). ``validator``: callable(model, device) -> success AUC (default:
    :class:`SequenceValidator`). ``on_step``: called as ``on_step(trainer, losses)`` after every
    step (tests, custom logging).
    """

    def __init__(self, config: TrainConfig, out_dir: Optional[Path] = None, base_dir: Optional[Path] = None,
                 context: Optional[DistributedContext] = None, dataset=None,
                 validator: Optional[Callable] = None, on_step: Optional[Callable] = None):
        self.config = config
        self.base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
        self.out_dir = Path(out_dir if out_dir is not None else config.out_dir)
        self.context = context or init_distributed(config.device)
        self.device = self.context.device
        seed_everything(config.seed, self.context.rank)
        # the builders run in this order: the model's random initial weights are the first draws after the seed
        self._build_model()
        self._build_optimisation()
        self._build_data(dataset)
        self.validator = validator
        if self.validator is None and config.validation.enabled:
            self.validator = SequenceValidator(config.validation, self.base_dir)
        self.on_step = on_step
        self._reset_run_state()

    def _build_model(self) -> None:
        """The model with its initial weights, on the device, with the configured training options."""
        config, ctx = self.config, self.context
        if config.model.modulation_layout == "published" and config.batch_size > ctx.world_size * config.accumulation_steps:
            logger.warning("model.modulation_layout is 'published': its reshape mixes the samples of a batch; "
                           "new training runs should use 'fixed'")
        model = build_model(config.model)
        if config.box_init_distance > 0 and not config.init_weights:
            initialise_box_output(model, config.box_init_distance)
        load_initial_weights(model, config.init_weights, config.init_backbone, self.base_dir)
        model = model.to(self.device)
        model.fft_correlation_in_training = config.correlation == "fft"
        if config.sync_batchnorm and ctx.is_distributed and self.device.type == "cuda":
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        self.model = model

    def _build_optimisation(self) -> None:
        """Schedule, optimizer, AMP scaler, loss weights and terms, distiller, micro-batching."""
        config = self.config
        self.schedule = EpochSchedule(config.schedule, config.epochs)
        if self.context.is_main:  # before the data are opened, so that a run that cannot start still shows it
            logger.info("%s", format_schedule(config.schedule, config.epochs))
        self.optimizer = build_optimizer(self.model, config.optimizer, config.schedule)
        self.use_amp = bool(config.amp and self.device.type == "cuda")
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.loss_weights = LossWeights(cls=config.loss.cls_weight, loc=config.loss.loc_weight)
        self.distiller = None
        self.loss_keys = LOSS_KEYS
        if config.distillation.enabled:
            from hift.training.distill import DISTILL_KEYS, Distiller

            distill = config.distillation
            teacher = str(_resolve(distill.teacher_weights, self.base_dir)) if distill.teacher_weights else ""
            self.distiller = Distiller(teacher, distill.score_weight, distill.box_weight, self.device)
            self.loss_keys = LOSS_KEYS + DISTILL_KEYS
        self.loss_semantics = LossSemantics(config.loss.cls1_pooling, config.loss.cls1_single_positive,
                                            config.loss.loc_decode)
        self.chunks = config.chunks_per_process(self.context.world_size)
        if config.backbone_bn_statistics == "search_pass":
            keep_search_pass_statistics(self.model, config.data.exemplar_size)

    def _build_data(self, dataset) -> None:
        """Pair dataset (given or built from ``config.data``), global batch sampler and loader."""
        from hift.data.pairs import GlobalBatchSampler, build_pair_dataset, make_loader

        config, ctx = self.config, self.context
        self.local_batch = config.local_batch_size(ctx.world_size)
        data_config = config.data
        if config.model.variant == "hft_rl" and data_config.cls2_label != "rectangle":
            # the "+HFT+RL" ablation is HiFT trained with the rectangle label: one key selects it
            data_config = dataclasses.replace(data_config, cls2_label="rectangle")
        self.dataset = dataset if dataset is not None else build_pair_dataset(data_config, self.base_dir)
        self.dataset_source = self.dataset  # the crops' dataset, also when a feature cache serves the steps
        if config.feature_cache.enabled:
            self.dataset = prepare_feature_cache(
                config, data_config, self.dataset, self.model, self.distiller, cache_folder(config, self.out_dir, self.base_dir),
                self.device, ctx.is_main, wait=lambda: barrier(ctx), progress=config.log.progress)
        self.steps_per_epoch = len(self.dataset) // config.batch_size
        if self.steps_per_epoch < 1:
            raise ConfigError(f"an epoch of {len(self.dataset)} pairs holds no global batch of {config.batch_size} "
                              "(raise data.samples_per_epoch or lower batch_size)")
        self.sampler = GlobalBatchSampler(len(self.dataset), config.batch_size, ctx.rank, ctx.world_size)
        self.loader = make_loader(self.dataset, self.sampler, config.num_workers,
                                  pin_memory=self.device.type == "cuda")

    def _reset_run_state(self) -> None:
        """A run at its start: counters, resume bookkeeping, stop request, logs, history."""
        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.best_auc = float("-inf")
        self.last_auc = float("nan")
        self.skipped_images = 0
        self.skipped_steps = 0
        self._restored_rng: Optional[Dict] = None
        self._resumed_step: Optional[int] = None
        self.stop = None  # a hift.io.signals.StopRequest: stop after the current step, resumable
        self.stopped_by = ""
        self._trainable: Optional[List[int]] = None
        self.net = self.model
        self._csv = None
        self._validation_csv = None
        self._tensorboard = None
        self.history: List[Dict[str, float]] = []

    # -- state -----------------------------------------------------------------------------

    @property
    def checkpoint_dir(self) -> Path:
        return self.out_dir / "checkpoints"

    def training_state(self) -> Dict:
        """Everything besides the model that a checkpoint holds (collective: call on every rank)."""
        rng = _gather_objects(rng_state(), self.context)
        return {
            "kind": STATE_KIND,
            "train_config": to_dict(self.config),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.schedule.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": rng,
            "world_size": self.context.world_size,
            "step": self.step,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "best_auc": self.best_auc if math.isfinite(self.best_auc) else None,
            "skipped_images": self.skipped_images,
            "skipped_steps": self.skipped_steps,
        }

    def save_checkpoint(self, path: Path) -> Optional[Path]:
        """Write model + training state to ``path`` atomically (rank 0 writes; collective)."""
        state = self.training_state()
        if self.context.is_main:
            save_checkpoint(path, self.model, **state)
        barrier(self.context)
        return Path(path) if self.context.is_main else None

    def resume(self, path: Path) -> None:
        """Continue the run saved in ``path`` (a checkpoint this trainer wrote)."""
        path = Path(path)
        data = read_checkpoint(path)
        if data.get("kind") != STATE_KIND:
            raise CheckpointError(f"{path}: holds no training state (a model-only checkpoint cannot be resumed; "
                                  "start a new run instead)")
        state, model_config, _ = split_checkpoint(data, path)
        ignore = {"backbone_pretrained": None}  # only says how a fresh model is initialised
        if {**to_dict(model_config), **ignore} != {**to_dict(self.config.model), **ignore}:
            raise CheckpointError(f"{path}: the checkpoint's model config differs from this run's model section")
        load_state_strict(self.model, state, path)
        scheduler = data["scheduler"]
        if scheduler.get("epochs") == self.config.epochs:
            self.schedule.load_state_dict(scheduler)
        elif scheduler.get("config") != to_dict(self.config.schedule):
            raise CheckpointError(f"{path}: the checkpoint's schedule section differs from this run's")
        # else: more (or fewer) epochs than planned: the schedule of the new count applies from here on
        try:
            self.optimizer.load_state_dict(data["optimizer"])
        except (ValueError, KeyError) as error:
            raise CheckpointError(f"{path}: optimizer state does not fit this model ({error})") from None
        if data.get("scaler"):
            self.scaler.load_state_dict(data["scaler"])
        self.step = int(data["step"])
        self.epoch = int(data["epoch"])
        self.batch_in_epoch = int(data["batch_in_epoch"])
        self.best_auc = float(data["best_auc"]) if data.get("best_auc") is not None else float("-inf")
        self.skipped_images = int(data.get("skipped_images", 0))
        self.skipped_steps = int(data.get("skipped_steps", 0))
        rng = data.get("rng") or []
        if len(rng) == self.context.world_size:
            self._restored_rng = rng[self.context.rank]
        else:
            logger.warning("%s: saved with %s processes, resumed with %d: RNG streams reseeded", path,
                           len(rng), self.context.world_size)
            seed_everything(self.config.seed + 7919 * self.step, self.context.rank)
        self._trainable = None  # re-derive the trainable set and the DDP wrapper for this epoch
        self._resumed_step = self.step

    # -- one step --------------------------------------------------------------------------

    def _configure_epoch(self, epoch: int) -> float:
        layers = self.schedule.trainable_layers(epoch)
        if layers != self._trainable:
            set_backbone_trainable(self.model, layers)
            self.net = wrap_model(self._network(), self.context)
            self._trainable = layers
        set_train_mode(self.model, layers)
        lr = self.schedule.lr(epoch)
        set_learning_rate(self.optimizer, lr)
        return lr

    def _network(self) -> torch.nn.Module:
        """What a step calls: the model, or its trunk-features entry when training from a feature cache."""
        if self.config.feature_cache.enabled:
            return TrunkFeatureModel(self.model)
        return self.model

    def _to_device(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        non_blocking = self.device.type == "cuda"
        return {k: v.to(self.device, non_blocking=non_blocking) for k, v in batch.items()}

    def train_step(self, batch: Dict[str, torch.Tensor]) -> Dict[str, float]:
        """One optimisation step on this process's share of a global batch; returns the loss terms
        averaged over processes (and micro-batches), plus ``grad_norm`` and ``skipped_step``."""
        batch = self._to_device(batch)
        parts = _split(batch, self.chunks)
        self.optimizer.zero_grad(set_to_none=True)
        sums = torch.zeros(len(self.loss_keys), dtype=torch.float64, device=self.device)
        for index, part in enumerate(parts):
            last = index == len(parts) - 1
            sync = contextlib.nullcontext() if last or not hasattr(self.net, "no_sync") else self.net.no_sync()
            with sync:
                with torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=self.use_amp):
                    outputs = self.net(*model_inputs(part))
                losses = hift_loss(outputs, part, self.loss_weights, self.config.loss.box_loss, self.loss_semantics)
                if self.distiller is not None:
                    losses = self.distiller.add_terms(losses, outputs, part)
                self.scaler.scale(losses["total"] / len(parts)).backward()
            sums += torch.stack([losses[k].detach().double() for k in self.loss_keys])
        means = all_reduce_mean(sums / len(parts), self.context)
        result = {k: float(v) for k, v in zip(self.loss_keys, means.tolist())}
        grad_norm = float("nan")
        if all(math.isfinite(v) for v in result.values()):
            self.scaler.unscale_(self.optimizer)
            parameters = [p for p in self.model.parameters() if p.grad is not None]
            if not self.config.optimizer.weight_decay_after_clip:
                add_weight_decay(parameters, self.config.optimizer.weight_decay)
            if self.config.optimizer.grad_clip > 0:
                grad_norm = float(torch.nn.utils.clip_grad_norm_(parameters, self.config.optimizer.grad_clip))
            self.scaler.step(self.optimizer)
            self.scaler.update()
            skipped = 0.0
        else:  # a non-finite loss on any rank: every rank skips this update (pysot does the same)
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped_steps += 1
            skipped = 1.0
        result["grad_norm"] = grad_norm
        result["skipped_step"] = skipped
        return result

    # -- the run ---------------------------------------------------------------------------

    def _open_logs(self) -> None:
        if not self.context.is_main or self._csv is not None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for stale in remove_stale_temporaries(self.checkpoint_dir):
            logger.info("removed %s, left by a write that was killed", stale)
        if self._resumed_step is not None:
            for name in ("train_log.csv", "validation.csv"):
                drop_rows_after(self.out_dir / name, self._resumed_step)
        write_text_atomic(self.out_dir / "config.yaml", config_to_yaml(self.config))
        self._csv = CsvLog(self.out_dir / "train_log.csv",
                           ["step", "epoch", "batch", "lr", *self.loss_keys, "grad_norm", "pairs_per_s",
                            "skipped_images", "skipped_steps", "time"])
        self._validation_csv = CsvLog(self.out_dir / "validation.csv", ["epoch", "step", "success_auc", "best_auc"])
        if self.config.log.tensorboard:
            self._tensorboard = _tensorboard_writer(self.out_dir / "tensorboard")

    def _close_logs(self) -> None:
        for log in (self._csv, self._validation_csv):
            if log is not None:
                log.close()
        if self._tensorboard is not None:
            self._tensorboard.close()
        self._csv = self._validation_csv = self._tensorboard = None

    def validate(self) -> float:
        """Success AUC of the current model on the validation set (rank 0 runs it; collective)."""
        auc = float("nan")
        if self.context.is_main and self.validator is not None:
            auc = float(self.validator(self.model, self.device))
        auc = broadcast_object(auc, self.context)
        set_train_mode(self.model, self._trainable or [])
        return auc

    def _end_of_epoch(self, finished_epoch: int) -> None:
        """After epoch ``finished_epoch`` (0-based): validation, then latest / epoch / best checkpoints."""
        cfg = self.config
        improved = False
        if self.validator is not None and (finished_epoch + 1) % max(1, cfg.validation.every_epochs) == 0:
            auc = self.validate()
            self.last_auc = auc
            improved = math.isfinite(auc) and auc > self.best_auc
            if improved:
                self.best_auc = auc
            if self.context.is_main:
                self._validation_csv.write({"epoch": finished_epoch + 1, "step": self.step, "success_auc": auc,
                                            "best_auc": self.best_auc})
                if self._tensorboard is not None:
                    self._tensorboard.add_scalar("val/success_auc", auc, self.step)
        self.save_checkpoint(self.checkpoint_dir / "latest.pt")
        if cfg.checkpoint.keep_epochs:
            self.save_checkpoint(self.checkpoint_dir / f"epoch_{finished_epoch + 1:03d}.pt")
        if improved:
            self.save_checkpoint(self.checkpoint_dir / "best.pt")

    def train(self, max_steps: Optional[int] = None) -> Dict:
        """Run until the last epoch (or ``max_steps`` total steps, default ``config.max_steps``).

        Returns a summary dict (steps, epochs, last losses, pairs/s, best AUC, checkpoint).
        """
        max_steps = self.config.max_steps if max_steps is None else max_steps
        progress = self._start_run(max_steps)
        meter = _RunMeter(start_step=self.step)
        try:
            while self.epoch < self.config.epochs and not meter.stopped:
                self._run_epoch(max_steps, progress, meter)
        finally:
            if progress is not None:
                progress.close()
            self._close_logs()
        return self._run_summary(meter)

    def _start_run(self, max_steps: int):
        """Open the logs, finish an epoch end a resumed run was cut off in; returns the progress bar."""
        cfg = self.config
        total_steps = cfg.epochs * self.steps_per_epoch
        goal = min(total_steps, max_steps) if max_steps else total_steps
        self._open_logs()
        if self._resumed_step is not None:
            self._complete_interrupted_epoch_end()
        if not (self.context.is_main and cfg.log.progress and goal > self.step):
            return None
        from tqdm import tqdm

        # smoothing 0: the remaining time from this sitting's mean rate, feature-cache builds included
        return tqdm(total=goal, initial=self.step, unit="step", desc="hift train", dynamic_ncols=True,
                    file=sys.stderr, smoothing=0)

    def _begin_epoch(self, epoch: int) -> Tuple[float, object]:
        """Trainable layers, learning rate, sampler position and RNG for ``epoch``; returns the
        learning rate and the batch iterator."""
        lr = self._configure_epoch(epoch)
        if (self.batch_in_epoch == 0 and self.config.schedule.reset_momentum_on_unfreeze
                and self.schedule.unfreezes_at(epoch)):
            self.optimizer.state.clear()  # the released code builds a fresh optimizer here
        self.sampler.set_epoch(epoch, start_batch=self.batch_in_epoch)
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        with torch.random.fork_rng(devices=[]):  # iterator creation draws a seed: keep it off the RNG
            iterator = iter(self.loader)
        if self._restored_rng is not None:
            set_rng_state(self._restored_rng)
            self._restored_rng = None
        return lr, iterator

    def _run_epoch(self, max_steps: int, progress, meter: "_RunMeter") -> None:
        """The batches of the current epoch from ``batch_in_epoch`` on, then its end (or the
        checkpoint of a stop)."""
        epoch = self.epoch
        if self.batch_in_epoch >= self.steps_per_epoch:  # saved just before the epoch-end work
            self.epoch, self.batch_in_epoch = epoch + 1, 0
            return
        lr, iterator = self._begin_epoch(epoch)
        meter.tick = time.perf_counter()
        for batch in iterator:
            self._run_batch(batch, epoch, lr, progress, meter)
            if (max_steps and self.step >= max_steps) or self._stop_requested():
                meter.stopped = True
                break
        if self.batch_in_epoch >= self.steps_per_epoch:
            self.epoch, self.batch_in_epoch = epoch + 1, 0
            self._end_of_epoch(epoch)
        elif meter.stopped:
            self.save_checkpoint(self.checkpoint_dir / "latest.pt")

    def _run_batch(self, batch: Dict, epoch: int, lr: float, progress, meter: "_RunMeter") -> None:
        """One step on ``batch``, then its bookkeeping: counters, history, logs, ``on_step``, the
        periodic checkpoint."""
        skipped = batch.pop("skipped", None)
        batch = {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}
        losses = self.train_step(batch)
        if skipped is not None:
            self.skipped_images += int(all_reduce_sum(skipped.sum().to(self.device), self.context).item())
        self.step += 1
        self.batch_in_epoch += 1
        last = meter.record(losses, lr, self.config.batch_size)
        self.history.append({"step": self.step, **last})
        if len(self.history) > 20000:  # recent steps only (a long run has ~10^5)
            del self.history[:10000]
        self._log_step(epoch, last, progress)
        if self.on_step is not None:
            self.on_step(self, losses)
        every = self.config.checkpoint.every_steps
        if every and self.step % every == 0 and self.batch_in_epoch < self.steps_per_epoch:
            self.save_checkpoint(self.checkpoint_dir / "latest.pt")

    def _run_summary(self, meter: "_RunMeter") -> Dict:
        elapsed = time.perf_counter() - meter.start_time
        steps_run = self.step - meter.start_step
        return {
            "steps": self.step, "steps_run": steps_run, "epoch": self.epoch, "seconds": elapsed,
            "pairs_per_s": steps_run * self.config.batch_size / elapsed if elapsed > 0 and steps_run else float("nan"),
            "loss": meter.last.get("total", float("nan")),
            "best_auc": self.best_auc if math.isfinite(self.best_auc) else None,
            "last_auc": self.last_auc, "skipped_images": self.skipped_images, "skipped_steps": self.skipped_steps,
            "checkpoint": str(self.checkpoint_dir / "latest.pt"), "stopped_by": self.stopped_by,
            "pairs_seen": self.step * self.config.batch_size,
            "eta_s": (self.config.epochs * self.steps_per_epoch - self.step) * elapsed / steps_run if steps_run else None,
        }

    def _stop_requested(self) -> bool:
        """Whether a stop signal reached any process (collective: every rank stops at the same step)."""
        local = bool(self.stop is not None and self.stop.requested)
        if self.context.is_distributed:
            flag = torch.tensor(float(local), device=self.device)
            local = all_reduce_sum(flag, self.context).item() > 0
        if local and not self.stopped_by:
            self.stopped_by = self.stop.name if self.stop is not None and self.stop.requested else "a signal"
        return local

    def _complete_interrupted_epoch_end(self) -> None:
        """A resumed run whose last epoch end was cut off after ``latest.pt`` (the first checkpoint
        written there): write the ``epoch_NNN.pt`` and ``best.pt`` it did not get to."""
        if self.batch_in_epoch != 0 or self.epoch == 0:
            return
        if self.config.checkpoint.keep_epochs:
            epoch_path = self.checkpoint_dir / f"epoch_{self.epoch:03d}.pt"
            if not epoch_path.is_file():
                self.save_checkpoint(epoch_path)
        if math.isfinite(self.best_auc):
            best = self.checkpoint_dir / "best.pt"
            stored = None
            if best.is_file():
                try:
                    stored = read_checkpoint(best).get("best_auc")
                except CheckpointError:
                    stored = None
            if stored is None or float(stored) < self.best_auc:
                self.save_checkpoint(best)

    def _log_step(self, epoch: int, values: Dict[str, float], progress) -> None:
        if not self.context.is_main:
            return
        if progress is not None:  # the postfix first: the update shows this step's values
            progress.set_postfix(loss=f"{values['total']:.4f}", lr=f"{values['lr']:.2e}",
                                 pairs_s=f"{values['pairs_per_s']:.1f}", pairs=self.step * self.config.batch_size,
                                 refresh=False)
            progress.update(1)
        every = max(1, self.config.log.every_steps)
        if self.step % every == 0 or self.step == 1:
            row = {"step": self.step, "epoch": epoch, "batch": self.batch_in_epoch, **values,
                   "skipped_images": self.skipped_images, "skipped_steps": self.skipped_steps,
                   "time": f"{time.time():.1f}"}
            self._csv.write(row)
            if self._tensorboard is not None:
                for key in (*self.loss_keys, "lr", "pairs_per_s", "grad_norm"):
                    self._tensorboard.add_scalar(f"train/{key}", values[key], self.step)
                self._tensorboard.add_scalar("train/skipped_images", self.skipped_images, self.step)


def format_summary(summary: Dict) -> str:
    """The one summary line printed at the end of ``hift train``."""
    best = summary.get("best_auc")
    parts = [f"hift train: {summary['steps']} steps ({summary['steps_run']} this run), epoch {summary['epoch']}",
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
