"""Optimisation schedule: learning rate per epoch, backbone freezing, SGD parameter groups.

The published schedule (HiFT's pysot configuration): 5 warm-up epochs whose learning rate steps
from 0.005 towards 0.01 geometrically (0.005 * 2 ** (e / 5)), then log-spaced from 0.01 down to
0.0001 over the remaining epochs; the learning rate is constant within an epoch. Backbone layers
1-2 are frozen for the whole run, layers 3-5 from epoch 10 on train at 0.1 x the learning rate.
Frozen layers keep their BatchNorm layers in eval mode.

The published scheduler multiplies that table by BASE_LR / start_lr = 0.5, so the rates its
optimizer really used are half the printed ones (``ScheduleConfig.lr_scale``; 0.5 in the paper
preset): :func:`learning_rates` returns the applied rates, :func:`format_schedule` lists them.
"""

from __future__ import annotations

import math
from typing import Dict, Iterable, List

import numpy as np
import torch
from torch import nn

from hift.training.config import OptimizerConfig, ScheduleConfig

HEAD_GROUP, BACKBONE_GROUP = 0, 1


def warmup_learning_rates(start_lr: float, end_lr: float, epochs: int) -> np.ndarray:
    """pysot's step warm-up with step 1: ``start * (end / start) ** (e / epochs)``, e = 0..epochs-1
    (``end`` itself is the first value of the main schedule)."""
    if epochs <= 0:
        return np.zeros(0)
    return start_lr * (end_lr / start_lr) ** (np.arange(epochs) / epochs)


def log_learning_rates(start_lr: float, end_lr: float, epochs: int) -> np.ndarray:
    """``epochs`` log-spaced values from ``start_lr`` to ``end_lr``, both included (``np.logspace``)."""
    if epochs <= 0:
        return np.zeros(0)
    return np.logspace(math.log10(start_lr), math.log10(end_lr), epochs)


def learning_rates(schedule: ScheduleConfig, epochs: int) -> np.ndarray:
    """Learning rate applied in every epoch of a run of ``epochs`` epochs (the table x ``lr_scale``)."""
    warmup = min(schedule.warmup_epochs, epochs)
    return schedule.lr_scale * np.concatenate([
        warmup_learning_rates(schedule.warmup_start_lr, schedule.warmup_end_lr, warmup),
        log_learning_rates(schedule.start_lr, schedule.end_lr, epochs - warmup),
    ])


def format_schedule(schedule: ScheduleConfig, epochs: int) -> str:
    """One line per epoch: the learning rate applied to the head and to the backbone layers
    (``-`` while they are frozen), and the printed table value when ``lr_scale`` is not 1."""
    rates = learning_rates(schedule, epochs)
    lines = [f"learning rate per epoch (lr_scale {schedule.lr_scale:g} x the warm-up/log table):"]
    for epoch, lr in enumerate(rates):
        backbone = (f"{lr * schedule.backbone_lr_multiplier:.10g}" if trainable_backbone_layers(schedule, epoch)
                    else "-")
        table = f"  (table {lr / schedule.lr_scale:.10g})" if schedule.lr_scale != 1 else ""
        lines.append(f"  epoch {epoch:3d}: head {lr:.10g}  backbone {backbone}{table}")
    return "\n".join(lines)


def trainable_backbone_layers(schedule: ScheduleConfig, epoch: int) -> List[int]:
    """Backbone layers (1..5) trained during ``epoch``."""
    if epoch < schedule.backbone_train_epoch:
        return []
    return sorted(set(schedule.backbone_train_layers))


def _modules(stage) -> List[nn.Module]:
    return list(stage) if isinstance(stage, (list, tuple, nn.ModuleList)) else [stage]


def backbone_stage_parameters(backbone: nn.Module) -> List[List[nn.Parameter]]:
    """Parameters of backbone layers 1..5 (``backbone.stages()``), one list per layer."""
    return [[p for m in _modules(stage) for p in m.parameters()] for stage in backbone.stages()]


def parameter_groups(model: nn.Module, schedule: ScheduleConfig) -> List[Dict]:
    """Three SGD groups: the head (everything outside the backbone's layers 1..5, learning-rate
    multiplier 1), the backbone layers that ever train (multiplier ``backbone_lr_multiplier``) and
    the last regression convolution (multiplier ``box_output_lr_multiplier``, 1 = published).

    Layers that never train are not in the optimizer. Frozen parameters of the backbone group get
    no gradient, and SGD leaves a parameter without gradient untouched (no weight decay, no
    momentum), so one optimizer serves the whole run.
    """
    stages = backbone_stage_parameters(model.backbone)
    in_stage = {id(p) for stage in stages for p in stage}
    box_output = list(model.head.box_output.parameters())
    separate = in_stage | {id(p) for p in box_output}
    head = [p for p in model.parameters() if id(p) not in separate]
    backbone = [p for layer in sorted(set(schedule.backbone_train_layers)) for p in stages[layer - 1]]
    return [
        {"params": head, "lr_multiplier": 1.0, "name": "head"},
        {"params": backbone, "lr_multiplier": schedule.backbone_lr_multiplier, "name": "backbone"},
        {"params": box_output, "lr_multiplier": schedule.box_output_lr_multiplier, "name": "box_output"},
    ]


def build_optimizer(model: nn.Module, optimizer: OptimizerConfig, schedule: ScheduleConfig) -> torch.optim.SGD:
    """SGD with momentum and weight decay over :func:`parameter_groups` (lr set per epoch).

    With ``weight_decay_after_clip`` false SGD gets no decay: :func:`add_weight_decay` adds it to
    the gradients before clipping instead.
    """
    decay = optimizer.weight_decay if optimizer.weight_decay_after_clip else 0.0
    return torch.optim.SGD(parameter_groups(model, schedule), lr=schedule.warmup_start_lr,
                           momentum=optimizer.momentum, weight_decay=decay)


def add_weight_decay(parameters: Iterable[nn.Parameter], weight_decay: float) -> None:
    """grad += weight_decay x parameter for every parameter with a gradient (as SGD does it)."""
    with torch.no_grad():
        for parameter in parameters:
            if parameter.grad is not None:
                parameter.grad.add_(parameter, alpha=weight_decay)


def keep_search_pass_statistics(model: nn.Module, template_size: int) -> List:
    """Make the backbone's template pass leave the BatchNorm running statistics alone.

    The published step runs the backbone twice, template then search, and each training-mode
    BatchNorm normalises each pass with its own batch statistics and updates its running
    statistics after both. With these hooks the template pass (inputs of ``template_size`` pixels)
    still normalises with its batch statistics but does not update them (momentum 0 for that pass;
    ``num_batches_tracked`` still counts it). Returns the hook handles.
    """
    norms = [m for m in model.backbone.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved: Dict[int, float] = {}

    def before(_module, inputs):
        if inputs[0].shape[-1] == template_size:
            for norm in norms:
                saved[id(norm)] = norm.momentum
                norm.momentum = 0.0

    def after(_module, _inputs, _output):
        for norm in norms:
            if id(norm) in saved:
                norm.momentum = saved.pop(id(norm))

    return [model.backbone.register_forward_pre_hook(before), model.backbone.register_forward_hook(after)]


def set_learning_rate(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Each group's learning rate = ``lr`` x its multiplier."""
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("lr_multiplier", 1.0)


def set_backbone_trainable(model: nn.Module, layers: Iterable[int]) -> None:
    """``requires_grad`` on for the parameters of backbone ``layers`` (1-based), off for the rest
    of the backbone's layers 1..5 (the rest of the model is always trained)."""
    layers = set(layers)
    for index, stage in enumerate(model.backbone.stages(), start=1):
        for module in _modules(stage):
            for parameter in module.parameters():
                parameter.requires_grad_(index in layers)


def set_train_mode(model: nn.Module, layers: Iterable[int]) -> None:
    """``model.train()``, then BatchNorm of the frozen backbone layers back to eval (fixed statistics)."""
    layers = set(layers)
    model.train()
    for index, stage in enumerate(model.backbone.stages(), start=1):
        if index in layers:
            continue
        for module in _modules(stage):
            for sub in module.modules():
                if isinstance(sub, nn.modules.batchnorm._BatchNorm):
                    sub.eval()


class EpochSchedule:
    """The schedule of one run: learning rate and trainable layers per epoch.

    It is a pure function of the configuration and the epoch; ``state_dict`` stores the
    configuration it was built with so that a resumed run can check it continues the same schedule.
    """

    def __init__(self, schedule: ScheduleConfig, epochs: int):
        self.config = schedule
        self.epochs = epochs
        self.rates = learning_rates(schedule, epochs)

    def lr(self, epoch: int) -> float:
        return float(self.rates[min(max(epoch, 0), len(self.rates) - 1)])

    def trainable_layers(self, epoch: int) -> List[int]:
        return trainable_backbone_layers(self.config, epoch)

    def unfreezes_at(self, epoch: int) -> bool:
        """True when ``epoch`` is the first epoch in which the backbone layers train."""
        return bool(self.trainable_layers(epoch)) and not self.trainable_layers(epoch - 1) and epoch > 0

    def state_dict(self) -> Dict:
        from hift.config import to_dict

        return {"config": to_dict(self.config), "epochs": self.epochs, "rates": [float(r) for r in self.rates]}

    def load_state_dict(self, state: Dict) -> None:
        rates = [float(r) for r in state.get("rates", [])]
        if rates and not np.allclose(rates, self.rates, rtol=1e-12, atol=0):
            from hift.errors import ConfigError

            raise ConfigError("the resumed checkpoint was trained with another learning-rate schedule "
                              "(schedule/epochs differ from this config)")
