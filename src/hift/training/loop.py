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

The run's other parts live beside it, each in its own module (their names stay importable from
here): :mod:`~hift.training.validation` (OPE by success AUC), :mod:`~hift.training.logs` (CSV and
TensorBoard logs, the summary line), :mod:`~hift.training.run_state` (RNG states, resume checks),
:mod:`~hift.training.init_weights` (initial weights).
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import torch

from hift.config import to_dict
from hift.errors import CheckpointError, ConfigError, HiftError
from hift.io.atomic import remove_stale_temporaries, write_text_atomic
from hift.io.checkpoint import load_state_strict, read_checkpoint, save_checkpoint
from hift.models.hift import build_model
from hift.training.config import TrainConfig, config_differences, config_to_yaml, is_resumable_change
from hift.training.distributed import (
    DistributedContext, all_reduce_mean, all_reduce_sum, barrier, broadcast_object, init_distributed,
    seed_everything, wrap_model,
)
from hift.training.feature_cache import TrunkFeatureModel, cache_folder, model_inputs, prepare_feature_cache
from hift.training.init_weights import initialise_box_output, load_initial_weights, resolve_path
from hift.training.logs import CsvLog, RunMeter, drop_rows_after, format_summary, tensorboard_writer
from hift.training.loss import LossSemantics, LossWeights, hift_loss
from hift.training.run_state import STATE_KIND, gather_objects, resumable_state, rng_state, set_rng_state
from hift.training.schedule import (
    EpochSchedule, add_weight_decay, build_optimizer, format_schedule, keep_search_pass_statistics,
    set_backbone_trainable, set_learning_rate, set_train_mode,
)
from hift.training.validation import SequenceValidator, success_auc

# names of the run's parts, importable from here as before the split
__all__ = [
    "Trainer", "LOSS_KEYS", "STATE_KIND", "SequenceValidator", "success_auc", "CsvLog", "drop_rows_after",
    "format_summary", "rng_state", "set_rng_state", "load_initial_weights", "initialise_box_output",
]

logger = logging.getLogger(__name__)

LOSS_KEYS = ("total", "cls1", "cls2", "iou")


def _split(batch: Dict[str, torch.Tensor], parts: int) -> List[Dict[str, torch.Tensor]]:
    if parts == 1:
        return [batch]
    size = next(iter(batch.values())).shape[0]
    if size % parts:
        raise ConfigError(f"local batch of {size} pairs does not split into {parts} micro-batches")
    step = size // parts
    return [{k: v[i * step:(i + 1) * step] for k, v in batch.items()} for i in range(parts)]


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
            if config.validation.root:
                self.validator.sequences()  # a missing or empty folder fails now, not after the first epoch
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
        self.dtype = getattr(torch, config.dtype)
        model = model.to(device=self.device, dtype=self.dtype)  # exact: float32 weights widen to float64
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
        self.use_amp = bool(config.amp and self.device.type == "cuda" and self.dtype == torch.float32)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.loss_weights = LossWeights(cls=config.loss.cls_weight, loc=config.loss.loc_weight)
        self.distiller = None
        self.loss_keys = LOSS_KEYS
        if config.distillation.enabled:
            from hift.training.distill import DISTILL_KEYS, Distiller

            distill = config.distillation
            teacher = str(resolve_path(distill.teacher_weights, self.base_dir)) if distill.teacher_weights else ""
            self.distiller = Distiller(teacher, distill.score_weight, distill.box_weight, self.device,
                                      distill.label_gate)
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
        self._saved_step: Optional[int] = None  # the step latest.pt holds (None: none written or read yet)
        self._in_batch = False  # inside _run_batch: a stop that cuts in there leaves the step half-done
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
        rng = gather_objects(rng_state(), self.context)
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
            try:
                save_checkpoint(path, self.model, **state)
            except HiftError:  # no log row may claim a step that no checkpoint holds
                from hift.io.logs import truncate_rows_after

                truncate_rows_after(self.out_dir / "train_log.csv", int(self._saved_step or 0))
                raise
            if Path(path).name == "latest.pt":
                self._saved_step = self.step
        barrier(self.context)
        return Path(path) if self.context.is_main else None

    def resume(self, path: Path) -> None:
        """Continue the run saved in ``path`` (a checkpoint this trainer wrote)."""
        path = Path(path)
        data = read_checkpoint(path)
        state = resumable_state(data, path, self.config.model)
        self._check_same_run(data, path)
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
        self._resumed_step = self._saved_step = self.step

    def _check_same_run(self, data: Dict, path: Path) -> None:
        """CheckpointError when ``path`` was written by a run of another config: resuming it would
        continue that run's weights on this run's data and overwrite this run's history. The model
        section is checked with the weights; keys a resume may change, and keys the checkpoint's
        version did not write, are not compared."""
        stored = data.get("train_config")
        if not isinstance(stored, dict):
            return
        ours = to_dict(self.config)
        for key, old, new in config_differences({k: v for k, v in stored.items() if k != "model"},
                                                {k: v for k, v in ours.items() if k != "model"}):
            if old is None or is_resumable_change(key):
                continue
            raise CheckpointError(f"{path}: written by a run with another config ({key} {old!r}, this run's "
                                  f"{new!r}); resume a run from its own checkpoints")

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
        """``batch`` on the device, the two crops in the model's ``dtype``; the labels keep their
        own type (the loss promotes them, see :mod:`hift.training.loss`)."""
        non_blocking = self.device.type == "cuda"
        moved = {k: v.to(self.device, non_blocking=non_blocking) for k, v in batch.items()}
        for key in ("template", "search"):
            if key in moved and moved[key].is_floating_point():
                moved[key] = moved[key].to(self.dtype)
        return moved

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
            self._tensorboard = tensorboard_writer(self.out_dir / "tensorboard")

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
        meter = RunMeter(start_step=self.step)
        try:
            while self.epoch < self.config.epochs and not meter.stopped:
                self._run_epoch(max_steps, progress, meter)
        finally:
            if progress is not None:
                progress.close()
            self._close_logs()
        return self._run_summary(meter)

    @property
    def planned_steps(self) -> int:
        """Steps to the last epoch (``epochs`` x ``steps_per_epoch``)."""
        return self.config.epochs * self.steps_per_epoch

    def step_goal(self, max_steps: int) -> int:
        """The step a run ends at: the last epoch's, or ``max_steps`` when that comes first (0: no limit)."""
        return min(self.planned_steps, max_steps) if max_steps else self.planned_steps

    def _start_run(self, max_steps: int):
        """Open the logs, finish an epoch end a resumed run was cut off in; returns the progress bar."""
        cfg = self.config
        goal = self.step_goal(max_steps)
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

    def _run_epoch(self, max_steps: int, progress, meter: RunMeter) -> None:
        """The batches of the current epoch from ``batch_in_epoch`` on, then its end (or the
        checkpoint of a stop)."""
        epoch = self.epoch
        if self.batch_in_epoch >= self.steps_per_epoch:  # saved just before the epoch-end work
            self.epoch, self.batch_in_epoch = epoch + 1, 0
            return
        lr, iterator = self._begin_epoch(epoch)
        try:
            for batch in iterator:
                self._run_batch(batch, epoch, lr, progress, meter)
                if (max_steps and self.step >= max_steps) or self._stop_requested():
                    meter.stopped = True
                    break
        except RuntimeError as error:
            if not self._worker_lost_to_stop(error):
                raise
            meter.stopped = True
            if self._in_batch:  # cut inside a step: its state is not whole, the last checkpoint is
                return
        if self.batch_in_epoch >= self.steps_per_epoch:
            self.epoch, self.batch_in_epoch = epoch + 1, 0
            self._end_of_epoch(epoch)
        elif meter.stopped:
            self.save_checkpoint(self.checkpoint_dir / "latest.pt")

    def _worker_lost_to_stop(self, error: RuntimeError) -> bool:
        """Whether ``error`` is the DataLoader's 'worker killed by signal' raised because the stop
        signal reached the worker too (``kill`` of the process group, ``pkill -f``): the signal
        reaches this process at about the same moment, so a second is allowed for it."""
        if "DataLoader worker" not in str(error) or self.stop is None:
            return False
        deadline = time.monotonic() + 1.0
        while not self.stop.requested and time.monotonic() < deadline:
            time.sleep(0.01)
        if self.stop.requested and not self.stopped_by:  # this process only: the others may be inside a step
            self.stopped_by = self.stop.name
        return self.stop.requested

    def _run_batch(self, batch: Dict, epoch: int, lr: float, progress, meter: RunMeter) -> None:
        """One step on ``batch``, then its bookkeeping: counters, history, logs, ``on_step``, the
        periodic checkpoint."""
        self._in_batch = True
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
        self._in_batch = False

    def _run_summary(self, meter: RunMeter) -> Dict:
        elapsed = time.perf_counter() - meter.start_time
        steps_run = self.step - meter.start_step
        return {
            "steps": self.step, "steps_run": steps_run, "epoch": self.epoch, "seconds": elapsed,
            "pairs_per_s": steps_run * self.config.batch_size / elapsed if elapsed > 0 and steps_run else float("nan"),
            "loss": meter.last.get("total", float("nan")),
            "best_auc": self.best_auc if math.isfinite(self.best_auc) else None,
            "last_auc": self.last_auc, "skipped_images": self.skipped_images, "skipped_steps": self.skipped_steps,
            "checkpoint": str(self.checkpoint_dir / "latest.pt"), "stopped_by": self.stopped_by,
            "checkpoint_step": self._saved_step,
            "pairs_seen": self.step * self.config.batch_size,
            "eta_s": (self.planned_steps - self.step) * elapsed / steps_run if steps_run else None,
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
