"""Typed training configuration (strict YAML: an unknown key is an error).

A run is described by one YAML file (presets in ``hift/configs``: ``hift_alexnet_paper``, the
ablation rows ``hift_ablation_*``, ``hift_effnet_lite0_shared``, ``cpu_smoke``, ...; ``extends:``
starts from another preset) whose sections map to the dataclasses below. The defaults are the
published HiFT settings as its configuration states them; where the published code did something
else (half the printed learning rates, its loss quirks) the default keeps hift's behaviour and
``hift_alexnet_paper`` sets the published value of the key. ``hift train --set section.key=value``
overrides single values (:func:`apply_overrides`).

Batch semantics: ``batch_size`` is the GLOBAL batch of one optimisation step, summed over all
processes and accumulation micro-batches. The published run used 220 pairs over 2 GPUs, i.e. 110
per GPU: ``batch_size: 220`` launched with ``torchrun --nproc_per_node 2``. Each process takes
``batch_size / world_size`` pairs, split into ``accumulation_steps`` micro-batches of
``batch_size / (world_size * accumulation_steps)`` (so a single CPU or GPU can run the published
global batch by accumulating); the loss of the step is the mean of the micro-batch losses.
``chunk_pairs`` fixes the chunk size instead (the published 110 pairs per GPU).
BatchNorm statistics are those of one micro-batch (see :mod:`hift.training.distributed`).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Literal, Sequence

import yaml

from hift.config import from_dict, preset_path, read_yaml, to_dict
from hift.data.pairs import DataConfig
from hift.errors import ConfigError
from hift.io.guard import SOURCE_PATH_KEYS, VALIDATION_ROOT_KEY, WEIGHTS_PATH_KEYS, config_key_value
from hift.models.config import ModelConfig


@dataclass
class OptimizerConfig:
    """SGD as published: momentum 0.9, weight decay 1e-4, gradient norm clipped to 10.

    ``weight_decay_after_clip``: true (published) lets SGD add the decay to the already clipped
    gradient, so the decay is never clipped; false adds it before clipping (the clip then bounds
    the norm of gradient + decay).
    """

    momentum: float = 0.9
    weight_decay: float = 1e-4
    grad_clip: float = 10.0  # 0 = no clipping
    weight_decay_after_clip: bool = True


@dataclass
class ScheduleConfig:
    """Learning rate per epoch and the backbone freezing schedule (published values).

    Warm-up (pysot "step" warm-up): epochs 0..warmup_epochs-1 use
    ``warmup_start_lr * (warmup_end_lr / warmup_start_lr) ** (epoch / warmup_epochs)``
    (0.005 rising towards 0.01); then ``epochs - warmup_epochs`` log-spaced values from ``start_lr``
    to ``end_lr`` (0.01 down to 0.0001), both ends included.

    Backbone: ``backbone_train_layers`` (published 3, 4, 5) are frozen before
    ``backbone_train_epoch`` (published 10) and trained from then on at
    ``backbone_lr_multiplier`` (0.1) x the learning rate; the other layers (1, 2) stay frozen for
    the whole run. Frozen layers keep their BatchNorm in eval mode (running statistics fixed).
    ``reset_momentum_on_unfreeze``: the released code builds a new optimizer when the backbone
    layers start training, which drops the momentum of the head; true reproduces that.

    ``lr_scale`` multiplies the whole table. The published scheduler scales its table by
    (the group's initial lr) / (the first post-warm-up value) = BASE_LR 0.005 / start_lr 0.01 = 0.5,
    so the published code applied HALF the schedule it printed (0.0025 at epoch 0, 0.005 at epoch
    5); the paper preset sets 0.5 to reproduce what that code did, 1.0 is the printed schedule.

    ``box_output_lr_multiplier`` scales the learning rate of the last regression convolution
    (1 = published). Its outputs are tanh codes that the loss decodes with atanh x 143 after a clip
    at +-0.99, so the IoU term is very steep in them and flat beyond the clip: one SGD step at the
    published 0.005-0.01 moves the codes by about 1 and puts them past the clip, after which the
    IoU term is 1 with no gradient for good (seen in small CPU runs with AlexNet and EfficientNet).
    0.1 keeps that step small.
    """

    warmup_epochs: int = 5
    warmup_start_lr: float = 0.005
    warmup_end_lr: float = 0.01
    start_lr: float = 0.01
    end_lr: float = 0.0001
    backbone_train_layers: List[int] = field(default_factory=lambda: [3, 4, 5])
    backbone_train_epoch: int = 10
    backbone_lr_multiplier: float = 0.1
    reset_momentum_on_unfreeze: bool = True
    box_output_lr_multiplier: float = 1.0
    lr_scale: float = 1.0


@dataclass
class CheckpointConfig:
    """``latest.pt`` every ``every_steps`` steps (0: only at epoch ends) and at every epoch end;
    ``epoch_NNN.pt`` per epoch when ``keep_epochs``; ``best.pt`` by validation AUC."""

    every_steps: int = 1000
    keep_epochs: bool = True


@dataclass
class ValidationConfig:
    """OPE validation after every ``every_epochs`` epochs; the best model by success AUC is kept.

    ``root`` empty: a fixed synthetic set (``sequences`` sequences of ``frames`` frames, scene seeds
    ``seed``, ``seed + 1``, ... from :mod:`hift.data.synthetic`); else a sequence folder
    (``<seq>/img/*.jpg`` + ``groundtruth.txt``), of which the first ``sequences`` (0 = all) are used,
    each cut to ``frames`` frames (0 = all).
    """

    enabled: bool = True
    every_epochs: int = 1
    root: str = ""
    sequences: int = 4
    frames: int = 60
    frame_height: int = 240
    frame_width: int = 320
    seed: int = 1000


@dataclass
class LogConfig:
    """CSV log (``train_log.csv``) every ``every_steps`` steps; TensorBoard when importable and
    ``tensorboard`` is true; a tqdm bar with loss, lr and pairs/s when ``progress``."""

    every_steps: int = 10
    tensorboard: bool = True
    progress: bool = True


@dataclass
class LossConfig:
    """Weights of the total loss (published: IoU 2.4, classification 1.0) and the box term:
    ``iou`` (1 - IoU, the reference) or ``giou`` (1 - GIoU with sorted corners, which also trains
    boxes that are inverted or miss the target; see :mod:`hift.training.loss`).

    The published loss's corner cases (:mod:`hift.training.loss`; the paper preset sets the
    published values): ``cls1_pooling`` ``batch`` (published: one mean over the positives and one
    over the negatives of the whole chunk) or ``sample``; ``cls1_single_positive`` ``dropped``
    (published: a chunk with exactly one positive cell has no positive term) or ``kept``;
    ``loc_decode`` ``replace`` (published: codes <= -1 / >= 1 become -0.99 / 0.99) or ``clip``
    (clamped to +-0.99 as the tracker decodes).
    """

    loc_weight: float = 2.4
    cls_weight: float = 1.0
    box_loss: Literal["iou", "giou"] = "iou"
    cls1_pooling: Literal["batch", "sample"] = "batch"
    cls1_single_positive: Literal["dropped", "kept"] = "kept"
    loc_decode: Literal["replace", "clip"] = "clip"


@dataclass
class DistillationConfig:
    """Distillation from NanoTrack v3 (:mod:`hift.training.distill`): ``enabled`` adds its terms to
    the loss; ``teacher_weights``: its ``nanotrackv3_state_dict.pt`` or the folder that holds it (empty: the
    folder ``$HIFT_NANOTRACK_V3_DIR`` names); ``score_weight`` / ``box_weight``: the weights of the
    score and box terms in the total loss. ``label_gate``: the ground truth overrides the teacher
    where they disagree on where the target is: the teacher's score is kept only at the cells
    inside the pair's target box and is zero elsewhere and on negative pairs, so a look-alike the
    teacher scores is taught as background (:func:`hift.training.distill.gate_by_label`)."""

    enabled: bool = False
    teacher_weights: str = ""
    score_weight: float = 1.0
    box_weight: float = 1.0
    label_gate: bool = False


@dataclass
class FeatureCacheConfig:
    """Frozen-trunk features computed once per training pair (:mod:`hift.training.feature_cache`).

    With a trunk that stays frozen for the whole run (``schedule.backbone_train_layers`` empty or
    unfrozen only after the last epoch), its output on a pair's crops never changes: ``enabled``
    computes it once per pair (with the pair's labels and, when distilling, the teacher's maps) into
    ``dir`` (empty: ``<out_dir>/feature_cache``) and trains the rest of the network on it. Only
    backbones with a separate frozen trunk offer it (``nanotrack_v3_mobilenet``).

    ``pair_epochs`` (0 = ``epochs``): how many epochs' worth of distinct pairs are cached; training
    epoch e uses the pairs of data epoch e mod ``pair_epochs``, so 0 trains on exactly the pairs of
    an uncached run and a smaller value reuses them. ``precision``: how the features are stored
    (``float16`` halves memory and disk at about 5e-4 relative error; ``float32`` is exact).
    A cache built from other data, another trunk or another teacher is refused, never mixed in.
    ``rolling``: each data epoch's shards are built when the first training epoch reading it starts
    (not all at the run's start), and shards no later epoch of the run reads are deleted; with
    ``pair_epochs`` 0 every epoch trains on new pairs, on the disk space of one data epoch.
    """

    enabled: bool = False
    dir: str = ""
    pair_epochs: int = 0
    rolling: bool = False
    shard_pairs: int = 512
    precision: Literal["float16", "float32"] = "float16"


@dataclass
class TrainConfig:
    """A whole training run. ``batch_size`` is the GLOBAL batch (published 220 = 2 GPUs x 110).

    ``amp``: mixed precision (float16 autocast and a gradient scaler) on CUDA; ignored on the CPU.
    ``device``: auto (this process's GPU when CUDA is present), cpu or cuda. ``num_workers``:
    DataLoader worker processes per training process. ``seed``: torch/numpy/python seed (plus the
    rank) for dropout and the like; the data pairs use ``data.seed``. ``max_steps`` (0 = no limit)
    stops a run early, e.g. for smoke tests and benchmarks. ``sync_batchnorm`` (CUDA + DDP only)
    computes BatchNorm statistics over all processes instead of per process.

    ``init_weights``: a model checkpoint (a released HiFT file or one hift wrote, same
    architecture as ``model``) loaded strictly before training, to fine-tune instead of training
    from scratch. ``init_backbone``: backbone weights only, e.g. pysot's ImageNet ``alexnet-bn.pth``
    (keys ``layer1.0.weight`` ...; ``backbone.`` and ``module.`` prefixes are accepted), loaded
    strictly into the backbone; the published run starts from those. Relative paths are taken from
    the config file's folder (the current directory for presets).

    ``box_init_distance`` (pixels; 0 = keep the network's own initialisation): when the model is
    not initialised from ``init_weights``, the last regression convolution starts with tiny
    weights (std 1e-3) and a bias of tanh(d / 143), so every cell first predicts a d-pixel margin
    on each side. With PyTorch's default initialisation each of the four output channels carries a
    random offset of about +-0.3 shared by all cells, and in most draws left + right or top +
    bottom is negative at every cell: every predicted box is inverted, 1 - IoU is 1 with zero
    gradient and the regression branch never trains (measured: the IoU term stayed at 1.0 for 30
    overfitting steps, AlexNet and pretrained EfficientNet-Lite0 alike). The released code has the
    same default initialisation; this is a deliberate change of the starting point, not of the loss.

    ``chunk_pairs`` (0 = one chunk per process and micro-batch): pairs per loss chunk. The
    published run used ``nn.DataParallel`` on 2 GPUs: each GPU computed the whole loss on its own
    110 pairs (cls1 means over its positives and negatives, BCE and IoU means, BatchNorm statistics,
    the published modulation reshape mixing only within them) and the two totals were averaged.
    A process splits its share of the global batch into chunks of ``chunk_pairs`` (at least
    ``accumulation_steps`` of them), computes each chunk's loss and steps on their mean. Under DDP,
    ``batch_size: 220`` over 2 ranks already gives chunks of 110; ``chunk_pairs: 110`` keeps that
    on one GPU. (DataParallel kept the first GPU's BatchNorm running statistics; DDP broadcasts
    rank 0's, chunks on one process update them one after the other.)

    ``correlation``: the depth-wise correlation while training: ``exact`` (the grouped
    convolution, as published) or ``fft`` (the same correlation through the FFT, about 4x faster
    backward on a CPU; equal to float32 rounding in the forward, gradients about 5e-4 relative off).

    ``dtype``: the floating type of the model, its inputs and so of the whole step (losses, box
    decoding, gradients, clipping, SGD): ``float32`` for training, ``float64`` to check the step
    against a float64 reference without float32 rounding (CPU; with ``correlation: exact``, no
    AMP, feature cache or distillation).

    ``backbone_bn_statistics``: the backbone runs twice per chunk, template then search, each pass
    normalised by its own batch statistics; ``both_passes`` (published) updates the running
    statistics after each pass (twice per step), ``search_pass`` only after the search pass.

    ``model.variant: hft_rl`` (the "+HFT+RL" ablation) is HiFT's network trained with the rectangle
    cls2 label, so it requires ``data.cls2_label: rectangle`` (its preset sets both); any other
    label is refused.
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    log: LogConfig = field(default_factory=LogConfig)
    distillation: DistillationConfig = field(default_factory=DistillationConfig)
    feature_cache: FeatureCacheConfig = field(default_factory=FeatureCacheConfig)
    epochs: int = 70
    batch_size: int = 220
    accumulation_steps: int = 1
    num_workers: int = 4
    amp: bool = True
    device: str = "auto"
    seed: int = 0
    max_steps: int = 0
    sync_batchnorm: bool = False
    init_weights: str = ""
    init_backbone: str = ""
    box_init_distance: float = 32.0
    chunk_pairs: int = 0
    correlation: Literal["exact", "fft"] = "fft"
    backbone_bn_statistics: Literal["both_passes", "search_pass"] = "both_passes"
    dtype: Literal["float32", "float64"] = "float32"
    out_dir: str = "runs/hift"

    def __post_init__(self):
        if self.epochs < 1:
            raise ValueError(f"epochs must be at least 1, got {self.epochs}")
        if self.batch_size < 1 or self.accumulation_steps < 1:
            raise ValueError("batch_size and accumulation_steps must be positive")
        if self.batch_size % self.accumulation_steps:
            raise ValueError(f"batch_size {self.batch_size} is not a multiple of accumulation_steps "
                             f"{self.accumulation_steps}")
        if self.chunk_pairs < 0:
            raise ValueError(f"chunk_pairs must be 0 or positive, got {self.chunk_pairs}")
        if self.feature_cache.pair_epochs < 0 or self.feature_cache.shard_pairs < 1:
            raise ValueError("feature_cache.pair_epochs must be 0 or positive and shard_pairs positive")
        if self.model.variant == "hft_rl" and self.data.cls2_label != "rectangle":
            raise ValueError("model.variant hft_rl is HiFT trained with the rectangle label: it needs "
                             f"data.cls2_label: rectangle, not {self.data.cls2_label} (preset hift_ablation_hft_rl)")
        if self.dtype == "float64" and (self.feature_cache.enabled or self.distillation.enabled):
            raise ValueError("dtype float64 trains the whole model from images: feature_cache and "
                             "distillation need dtype float32")
        if self.dtype == "float64" and self.correlation == "fft":
            raise ValueError("dtype float64 needs correlation: exact (the FFT correlation computes in float32)")
        bad = [layer for layer in self.schedule.backbone_train_layers if not 1 <= layer <= 5]
        if bad:
            raise ValueError(f"schedule.backbone_train_layers: layer {bad[0]} is not in 1..5")

    def local_batch_size(self, world_size: int) -> int:
        """Pairs per process per step (global batch / world size)."""
        if self.batch_size % (world_size * self.accumulation_steps):
            raise ConfigError(f"batch_size {self.batch_size} is not divisible by world size {world_size} x "
                              f"accumulation_steps {self.accumulation_steps}")
        local = self.batch_size // world_size
        if self.chunk_pairs and local % self.chunk_pairs:
            raise ConfigError(f"chunk_pairs {self.chunk_pairs} does not divide the {local} pairs per process "
                              f"(batch_size {self.batch_size} / world size {world_size})")
        return local

    def chunks_per_process(self, world_size: int) -> int:
        """Loss chunks (micro-batches) each process splits its share of a step into."""
        local = self.local_batch_size(world_size)
        chunks = max(self.accumulation_steps, local // self.chunk_pairs if self.chunk_pairs else 1)
        if local % chunks:
            raise ConfigError(f"the {local} pairs per process do not split into {chunks} chunks")
        return chunks


def parse_override(text: str) -> tuple:
    """``section.key=value`` -> (["section", "key"], value), the value parsed as YAML (so numbers,
    booleans and lists work: ``schedule.backbone_train_layers=[3,4]``)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE (e.g. batch_size=32)")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() != "" else ""
    except yaml.YAMLError:
        value = raw
    return parts, value


def _list_index(part: str) -> int:
    """A list position of a ``--set`` key: digits only (Python's negative indexes would address an
    item by its distance from the end, which a config key never means)."""
    if not part.isdigit():
        raise ValueError(part)
    return int(part)


def apply_overrides(data: Dict[str, Any], overrides: Sequence[str]) -> Dict[str, Any]:
    """A copy of the YAML mapping ``data`` with each ``section.key=value`` applied.

    Unknown keys are caught afterwards by the strict dataclass loader; list items are addressed by
    index (``data.sources.0.root=/data/vid/crop511``).
    """
    data = copy.deepcopy(data)
    for text in overrides:
        parts, value = parse_override(text)
        node: Any = data
        for depth, part in enumerate(parts[:-1]):
            if isinstance(node, list):
                try:
                    node = node[_list_index(part)]
                except (ValueError, IndexError):
                    raise ConfigError(f"--set {text!r}: {'.'.join(parts[:depth + 1])} is not an index of the list") from None
                continue
            if not isinstance(node, dict):
                raise ConfigError(f"--set {text!r}: {'.'.join(parts[:depth])} is not a section")
            node = node.setdefault(part, {})
        last = parts[-1]
        if isinstance(node, list):
            try:
                node[_list_index(last)] = value
            except (ValueError, IndexError):
                raise ConfigError(f"--set {text!r}: {last!r} is not an index of the list") from None
        elif isinstance(node, dict):
            node[last] = value
        else:
            raise ConfigError(f"--set {text!r}: {'.'.join(parts[:-1])} is not a section")
    return data


def resolve_config_path(name: str) -> Path:
    """A YAML file path, or the name of a preset in ``hift/configs`` (``cpu_smoke``)."""
    path = Path(name)
    if path.is_file():
        return path
    if path.is_dir():
        raise ConfigError(f"{name}: is a folder, not a YAML config file")
    if len(path.parts) > 1 or name.startswith(".") or path.suffix.lower() in (".yaml", ".yml"):
        raise ConfigError(f"{name}: no such config file")
    return preset_path(name)


def merge_mappings(base: Dict[str, Any], changes: Dict[str, Any]) -> Dict[str, Any]:
    """``base`` with ``changes`` applied: mappings merge key by key, anything else is replaced."""
    merged = copy.deepcopy(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_mappings(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def read_config_mapping(name: str, _seen: tuple = ()) -> Dict[str, Any]:
    """The YAML mapping of a preset or file. ``extends: OTHER`` (a preset name or a path relative to
    this file) starts from OTHER's mapping and changes only what this file sets."""
    path = resolve_config_path(name)
    try:
        data = read_yaml(path)  # strict: UTF-8 text, no key twice
    except OSError as error:
        raise ConfigError(f"{path}: cannot read config ({error.strerror or error})") from None
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({str(error).splitlines()[0]})") from None
    if data is None:
        raise ConfigError(f"{path}: the config is empty (a YAML mapping of sections is expected)")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: extends must name a preset or a YAML file")
    if path.resolve() in _seen:
        raise ConfigError(f"{path}: extends loops back to itself")
    relative = path.parent / base
    base_name = str(relative) if relative.is_file() else base
    return merge_mappings(read_config_mapping(base_name, _seen + (path.resolve(),)), data)


def load_train_config(name: str, overrides: Sequence[str] = ()) -> TrainConfig:
    """The TrainConfig of a preset or YAML file, with ``--set`` overrides applied, strictly."""
    path = resolve_config_path(name)
    data = read_config_mapping(name)
    config = from_dict(TrainConfig, data, where=str(path))  # the file's own mistakes name the file
    if not overrides:
        return config
    changed = apply_overrides(data, overrides)
    try:
        return from_dict(TrainConfig, changed, where="--set")
    except ConfigError as error:  # ... and those of --set name the command line
        raise ConfigError(f"{name} with --set: {str(error)[len('--set.'):]}") from None


def train_config_from_dict(data: Dict[str, Any], where: str = "config") -> TrainConfig:
    return from_dict(TrainConfig, data, where=where)


def config_to_yaml(config: TrainConfig) -> str:
    return yaml.safe_dump(to_dict(config), sort_keys=False)


# what may differ when a run is resumed: how long it runs and how it reports, not what it learns
RESUMABLE_CHANGES = ("epochs", "max_steps", "device", "num_workers", "out_dir", "log.", "checkpoint.",
                     "validation.every_epochs", "validation.enabled")


def config_differences(old: Any, new: Any, prefix: str = "") -> List[tuple]:
    """(dotted key, old value, new value) of every leaf that differs between two config mappings
    (``to_dict`` form); a key only one side has counts with None on the other."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: List[tuple] = []
        for key in list(old) + [k for k in new if k not in old]:
            out += config_differences(old.get(key), new.get(key), f"{prefix}{key}.")
        return out
    return [] if old == new else [(prefix.rstrip("."), old, new)]


def is_resumable_change(key: str) -> bool:
    """Whether a resumed run may differ from its start in ``key`` (see ``RESUMABLE_CHANGES``)."""
    return any(key == k or (k.endswith(".") and key.startswith(k)) for k in RESUMABLE_CHANGES)


# the keys that name files or folders: those training reads (the guard's table) and the feature cache's
_PATH_KEYS = (VALIDATION_ROOT_KEY, *WEIGHTS_PATH_KEYS, ("feature_cache", "dir"))


def with_absolute_paths(config: TrainConfig, base_dir: Path) -> TrainConfig:
    """A copy of ``config`` whose relative file and folder paths are absolute, taken from
    ``base_dir`` as training reads them (``~`` expanded; links kept). A run stores this form in
    its config.yaml and checkpoints, so ``--resume`` reads the same data from any folder."""
    import os
    from dataclasses import replace

    def absolute(value: str) -> str:
        if not value:
            return value
        path = Path(value).expanduser()
        return value if path.is_absolute() else os.path.abspath(Path(base_dir) / path)

    sources = [replace(source, **{key: absolute(getattr(source, key)) for key in SOURCE_PATH_KEYS})
               for source in config.data.sources]
    config = replace(config, data=replace(config.data, sources=sources))
    for section, key in _PATH_KEYS:
        value = absolute(config_key_value(config, section, key))
        if section is None:
            config = replace(config, **{key: value})
        else:
            config = replace(config, **{section: replace(getattr(config, section), **{key: value})})
    return config


__all__ = [
    "OptimizerConfig", "ScheduleConfig", "CheckpointConfig", "ValidationConfig", "LogConfig", "LossConfig",
    "TrainConfig", "apply_overrides", "load_train_config", "train_config_from_dict", "config_to_yaml",
    "resolve_config_path", "RESUMABLE_CHANGES", "config_differences", "is_resumable_change", "with_absolute_paths",
]


# values a run cannot train with, found before any work starts (one line each, exit code 2)
_POSITIVE = ("schedule.warmup_start_lr", "schedule.warmup_end_lr", "schedule.start_lr", "schedule.end_lr",
             "schedule.lr_scale")
_AT_LEAST = {"validation.every_epochs": 1, "validation.frame_height": 16, "validation.frame_width": 16}
_UNIT_INTERVAL = ("optimizer.momentum", "data.negative", "data.gray", "data.template.blur", "data.template.flip",
                  "data.search.blur", "data.search.flip", "data.distractor_centre")  # probabilities
_SIGNED = ("seed", "validation.seed")  # ints that may be negative
# the data section: keys of one source (``data.sources.N.key``) are checked by their last part
_DATA_POSITIVE = ("context_amount",)
_DATA_AT_LEAST = {"max_tries": 1, "exemplar_size": 1, "instance_size": 1, "crop_size": 1, "num_sequences": 1,
                  "num_frames": 2, "frame_height": 16, "frame_width": 16}
_DATA_SIGNED = {"num_use": -1, "seed": None}  # the least value (-1: every track once); None: any


def _config_values(node, prefix: str = ""):
    """(dotted key, value) of every leaf of a nested config dataclass; list items by index."""
    from dataclasses import fields, is_dataclass

    for item in fields(node):
        value = getattr(node, item.name)
        key = f"{prefix}{item.name}"
        if is_dataclass(value):
            yield from _config_values(value, f"{key}.")
        elif isinstance(value, (list, tuple)):
            for index, entry in enumerate(value):
                if is_dataclass(entry):
                    yield from _config_values(entry, f"{key}.{index}.")
                else:
                    yield f"{key}.{index}", entry
        else:
            yield key, value


def _check_validation_size(config: TrainConfig, where: str, key: str, value) -> None:
    """validation.frames / sequences: 0 = all of a validation root's; the synthetic set (no root)
    has to be given a size."""
    smallest = 2 if key == "validation.frames" else 1
    if value < smallest and (value != 0 or not config.validation.root):
        raise ConfigError(f"{where}: {key} must be at least {smallest}"
                          f"{' (or 0 = all, with validation.root)' if value <= 0 else ''}, got {value:g}")


def _check_number(config: TrainConfig, where: str, key: str, value) -> None:
    """The bounds of one numeric leaf ``key`` (see :func:`check_train_config`)."""
    if key in _POSITIVE and value <= 0:
        raise ConfigError(f"{where}: {key} must be positive, got {value:g}")
    if key in _AT_LEAST and value < _AT_LEAST[key] and (not key.startswith("validation.") or config.validation.enabled):
        raise ConfigError(f"{where}: {key} must be at least {_AT_LEAST[key]}, got {value:g}")
    if key in _UNIT_INTERVAL and not 0 <= value <= 1:
        raise ConfigError(f"{where}: {key} must lie in 0..1, got {value:g}")
    if key in ("validation.frames", "validation.sequences") and config.validation.enabled:
        _check_validation_size(config, where, key, value)
    top, name = key.split(".")[0], key.split(".")[-1]
    if top == "data":
        _check_data_number(where, key, name, value)
    elif value < 0 and top != "model" and key not in _SIGNED:
        raise ConfigError(f"{where}: {key} must not be negative, got {value:g}")


def _check_data_number(where: str, key: str, name: str, value) -> None:
    """The bounds of a number of the data section (``name``: its last key part)."""
    if name in _DATA_POSITIVE and value <= 0:
        raise ConfigError(f"{where}: {key} must be positive, got {value:g}")
    if name in _DATA_AT_LEAST and value < _DATA_AT_LEAST[name]:
        raise ConfigError(f"{where}: {key} must be at least {_DATA_AT_LEAST[name]}, got {value:g}")
    least = _DATA_SIGNED.get(name, 0)
    if least is not None and value < least:
        what = "must not be negative" if least == 0 else f"must be at least {least} ({least}: all)"
        raise ConfigError(f"{where}: {key} {what}, got {value:g}")


def check_train_config(config: TrainConfig, where: str = "config") -> None:
    """ConfigError for a value no run can use: a NaN or infinite number anywhere, a learning rate
    that is not positive, a negative count (workers, steps, clip), a validation of no frames."""
    for key, value in _config_values(config):
        if isinstance(value, bool):
            continue
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{where}: {key} is {value}; it must be a finite number")
        if isinstance(value, (int, float)):
            _check_number(config, where, key, value)
