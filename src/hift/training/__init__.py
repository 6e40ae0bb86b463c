"""Training: loss, optimiser schedule, loop, distributed.

Modules:

- :mod:`~hift.training.loss`: the published loss as pure functions (``hift_loss(outputs, batch)``);
- :mod:`~hift.training.config`: :class:`~hift.training.config.TrainConfig` (strict YAML; presets
  in ``hift/configs``; ``load_train_config(name, ["key.sub=value", ...])``). ``batch_size`` is the
  GLOBAL batch (published 220 = 2 GPUs x 110);
- :mod:`~hift.training.schedule`: learning rate per epoch (warm-up, then log-spaced), backbone
  freezing with a layer learning-rate multiplier, SGD parameter groups;
- :mod:`~hift.training.loop`: :class:`~hift.training.loop.Trainer` (steps, atomic checkpoints,
  exact ``resume``), with its parts :mod:`~hift.training.validation` (OPE by success AUC),
  :mod:`~hift.training.logs` (CSV/TensorBoard logs), :mod:`~hift.training.run_state` (RNG
  states, resume checks) and :mod:`~hift.training.init_weights` (initial weights);
- :mod:`~hift.training.distributed`: plain DDP from torchrun's environment (gloo on CPU, NCCL on GPU);
- :mod:`~hift.training.bench`: ``python -m hift.training.bench`` measures training pairs/s.

From Python::

    from hift.training.config import load_train_config
    from hift.training.loop import Trainer

    trainer = Trainer(load_train_config("cpu_smoke", ["out_dir=runs/smoke"]))
    summary = trainer.train()          # or trainer.resume(path) first

From the shell: ``hift train --config cpu_smoke`` (one process) or
``torchrun --nproc_per_node N -m hift train --config ...`` (DDP).
"""
