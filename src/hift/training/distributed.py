"""Plain DistributedDataParallel, launched with ``torchrun``; one process without a launcher.

``torchrun --nproc_per_node N -m hift train ...`` (or ``torchrun --nproc_per_node N
$(which hift) train ...``) sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT in
each process's environment; :func:`init_distributed` reads them and joins the process group
(NCCL when the processes drive GPUs, gloo on the CPU). Without those variables the run is a single
process. A partial set (e.g. RANK without WORLD_SIZE) is an error naming what is missing, so a
half-configured launch never trains N independent copies silently.

Batch semantics (see :class:`hift.training.config.TrainConfig`): ``batch_size`` is the GLOBAL
batch of one optimisation step; each of the W processes takes ``batch_size / W`` consecutive pairs
of it (:class:`hift.data.pairs.GlobalBatchSampler`), computes the loss on them and DDP averages the
gradients, i.e. the step minimises the mean of the per-process losses, as the published
DataParallel training (220 = 2 GPUs x 110) did: each GPU's chunk had its own loss (cls1 means over
its own positives and negatives, BCE and IoU means, BatchNorm statistics) and the two were
averaged. ``batch_size: 220`` on 2 ranks is therefore the published step; on one process
``chunk_pairs: 110`` splits the batch the same way (tested on the reference batch split 2 + 2:
``tests/test_training_ddp_chunks.py``). BatchNorm statistics are per process (per
micro-batch with gradient accumulation) unless ``sync_batchnorm`` is set (CUDA only), also as in
the published training.

Seeding: each rank seeds torch/numpy/python with ``seed + rank`` (so dropout masks differ between
ranks, as independent GPUs would); the data pairs do not use these generators at all (each pair is
a function of (data seed, epoch, index)), so they are identical whatever the world size.
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
import torch
import torch.distributed as dist

from hift.errors import InputError

LAUNCH_VARIABLES = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
RENDEZVOUS_VARIABLES = ("MASTER_ADDR", "MASTER_PORT")


@dataclass
class DistributedContext:
    """Where this process stands: rank, world size, local rank, device and backend."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: Optional[str] = None  # None: no process group (single process)

    @property
    def is_distributed(self) -> bool:
        return self.backend is not None

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _int_env(name: str, environ) -> int:
    value = environ[name]
    try:
        return int(value)
    except ValueError:
        raise InputError(f"environment variable {name}={value!r} is not an integer") from None


def launch_info(environ=None) -> Optional[tuple]:
    """(rank, world size, local rank) from a launcher's environment, or None without a launcher.

    A partial set of RANK / WORLD_SIZE / LOCAL_RANK, or a launch without MASTER_ADDR/MASTER_PORT,
    raises :class:`InputError` naming the missing variables.
    """
    environ = os.environ if environ is None else environ
    present = [name for name in LAUNCH_VARIABLES if environ.get(name, "") != ""]
    if not present:
        return None
    missing = [name for name in LAUNCH_VARIABLES if name not in present]
    if missing:
        raise InputError(
            f"distributed launch half configured: {', '.join(present)} set but {', '.join(missing)} missing "
            "(launch with torchrun, or unset them for a single process)")
    rank, world_size, local_rank = (_int_env(name, environ) for name in LAUNCH_VARIABLES)
    if world_size < 1 or not 0 <= rank < world_size:
        raise InputError(f"distributed launch: RANK={rank} is not in 0..WORLD_SIZE-1 (WORLD_SIZE={world_size})")
    if local_rank < 0:
        raise InputError(f"distributed launch: LOCAL_RANK={local_rank} is negative")
    if world_size > 1:
        missing = [name for name in RENDEZVOUS_VARIABLES if environ.get(name, "") == ""]
        if missing:
            raise InputError(f"distributed launch: {', '.join(missing)} not set (torchrun sets them)")
    return rank, world_size, local_rank


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``auto``: this process's GPU (cuda:LOCAL_RANK) when CUDA is present, else the CPU."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError("device 'cuda' requested but no CUDA device is available (use --device cpu)")
        if device == "cuda":
            if local_rank >= torch.cuda.device_count():
                raise InputError(f"LOCAL_RANK {local_rank} but only {torch.cuda.device_count()} CUDA devices")
            device = f"cuda:{local_rank}"
        return torch.device(device)
    if device != "cpu":
        raise InputError(f"unknown device {device!r} (use auto, cpu or cuda)")
    return torch.device("cpu")


def init_distributed(device: str = "auto", environ=None, timeout_minutes: float = 30.0) -> DistributedContext:
    """Join the process group a launcher described, or describe a single process.

    Backend: NCCL for CUDA devices, gloo for the CPU. Safe to call when a group already exists
    (tests that spawn processes themselves): the existing group is used.
    """
    info = launch_info(environ)
    if info is None or info[1] == 1 and not dist.is_initialized():
        local_rank = info[2] if info else 0
        return DistributedContext(0, 1, local_rank, resolve_device(device, local_rank), None)
    rank, world_size, local_rank = info
    torch_device = resolve_device(device, local_rank)
    backend = "nccl" if torch_device.type == "cuda" else "gloo"
    if torch_device.type == "cuda":
        torch.cuda.set_device(torch_device)
    if not dist.is_initialized():
        import datetime

        dist.init_process_group(backend, rank=rank, world_size=world_size,
                                timeout=datetime.timedelta(minutes=timeout_minutes))
    else:
        backend = dist.get_backend()
    return DistributedContext(rank, world_size, local_rank, torch_device, backend)


def seed_everything(seed: int, rank: int = 0) -> None:
    """Seed python, numpy and torch (all devices) with ``seed + rank``."""
    value = int(seed) + int(rank)
    random.seed(value)
    np.random.seed(value % 2**32)
    torch.manual_seed(value)


def barrier(context: DistributedContext) -> None:
    if context.is_distributed:
        dist.barrier()


def all_reduce_mean(tensor: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    """Mean of ``tensor`` over the processes (a copy; the input is unchanged)."""
    if not context.is_distributed:
        return tensor.clone()
    out = tensor.detach().clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out / context.world_size


def all_reduce_sum(tensor: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    if not context.is_distributed:
        return tensor.clone()
    out = tensor.detach().clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out


def broadcast_object(value: Any, context: DistributedContext, source: int = 0) -> Any:
    """``value`` of rank ``source`` on every rank."""
    if not context.is_distributed:
        return value
    holder = [value]
    dist.broadcast_object_list(holder, src=source)
    return holder[0]


def wrap_model(model: torch.nn.Module, context: DistributedContext) -> torch.nn.Module:
    """DDP wrapper for a distributed run (parameters that do not require grad are left out, so the
    wrapper must be rebuilt when the trainable set changes), the model itself otherwise.

    Buffers (BatchNorm running statistics) are broadcast from rank 0 before every forward, so all
    ranks hold rank 0's statistics, as DataParallel replicas did in the published training.
    Unused parameters are allowed: some ablation variants build modules their forward skips
    (e.g. the position embedding of ``baseline``).
    """
    if not context.is_distributed:
        return model
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [context.device.index] if context.device.type == "cuda" else None
    # buffers are broadcast by default (the keyword is deprecated in recent torch, so not passed)
    return DistributedDataParallel(model, device_ids=device_ids, find_unused_parameters=True)


def cleanup(context: DistributedContext) -> None:
    if context.is_distributed and dist.is_initialized():
        dist.destroy_process_group()
