"""Training throughput: ``python -m hift.training.bench``.

Runs real training steps (forward, loss, backward, clipping, SGD) of a :class:`Trainer` on
synthetic pairs and reports pairs per second, excluding the first (warm-up) steps. ``--pipeline``
times the whole loop with the DataLoader producing pairs (``--workers`` processes); without it the
batches are made once beforehand, so only the optimisation step is timed.

    python -m hift.training.bench --backbone alexnet --batch-size 8 --steps 4 --threads 2
    python -m hift.training.bench --backbone alexnet --train-layers 3,4,5 ...
    python -m hift.training.bench --backbone efficientnet_lite0 ...
"""

from __future__ import annotations

import argparse
import tempfile
import time
from typing import Dict, List, Optional

import torch


class _Repeat(torch.utils.data.Dataset):
    """A few precomputed pairs served for every index (no data cost in the timing)."""

    def __init__(self, pairs: List[Dict]):
        self.pairs = pairs

    def __len__(self) -> int:
        return 10 ** 6

    def __getitem__(self, item):
        index = item[1] if isinstance(item, (tuple, list)) else item
        return self.pairs[index % len(self.pairs)]


def bench_training(backbone: str = "alexnet", batch_size: int = 8, steps: int = 4, warmup: int = 1,
                   train_layers: Optional[List[int]] = None, pipeline: bool = False, workers: int = 0,
                   pretrained: bool = False) -> Dict[str, float]:
    """Pairs/s of training steps; ``train_layers`` None = published epochs 0-9 (whole backbone
    frozen), e.g. [3, 4, 5] = from epoch 10 (layers 3-5 trained at 0.1 x lr)."""
    from hift.data.pairs import build_pair_dataset
    from hift.training.config import load_train_config
    from hift.training.loop import Trainer

    sets = [f"model.backbone={backbone}", f"model.backbone_pretrained={str(pretrained).lower()}",
            f"batch_size={batch_size}", f"data.samples_per_epoch={batch_size * (steps + warmup + 1)}",
            "epochs=1", f"num_workers={workers if pipeline else 0}", "validation.enabled=false",
            "checkpoint.every_steps=0", "checkpoint.keep_epochs=false", "log.progress=false", "log.tensorboard=false",
            "device=cpu"]
    if train_layers:
        sets += [f"schedule.backbone_train_layers={list(train_layers)}", "schedule.backbone_train_epoch=0"]
    else:
        sets += ["schedule.backbone_train_epoch=100"]
    with tempfile.TemporaryDirectory() as out:
        config = load_train_config("cpu_smoke", sets + [f"out_dir={out}"])
        dataset = None
        if not pipeline:
            source = build_pair_dataset(config.data)
            dataset = _Repeat([source[(0, k)] for k in range(batch_size)])
        stamps = []
        trainer = Trainer(config, dataset=dataset, on_step=lambda t, losses: stamps.append(time.perf_counter()))
        trainer.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        trainer.save_checkpoint = lambda path: None  # time the steps, not the final checkpoint write
        trainer.train(max_steps=warmup + steps)
    elapsed = stamps[-1] - stamps[warmup - 1] if warmup else stamps[-1] - stamps[0]
    timed = steps if warmup else steps - 1
    return {"pairs_per_s": timed * batch_size / elapsed, "seconds_per_step": elapsed / timed,
            "loss": trainer.history[-1]["total"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hift.training.bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--backbone", default="alexnet", choices=["alexnet", "efficientnet_lite0"])
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=4, help="timed steps (after --warmup steps)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--train-layers", default="", help="backbone layers trained, e.g. 3,4,5 (default: none, "
                        "as in the published epochs 0-9)")
    parser.add_argument("--pipeline", action="store_true", help="include the data pipeline (DataLoader)")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader workers with --pipeline")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--pretrained", action="store_true", help="load the backbone's ImageNet weights")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    layers = [int(v) for v in args.train_layers.split(",") if v.strip()]
    result = bench_training(args.backbone, args.batch_size, args.steps, args.warmup, layers or None,
                            args.pipeline, args.workers, args.pretrained)
    trained = f"backbone layers {args.train_layers} trained" if layers else "backbone frozen"
    print(f"training: {result['pairs_per_s']:.2f} pairs/s ({result['seconds_per_step']:.2f} s/step), {args.backbone}, "
          f"{trained}, batch {args.batch_size}, {args.steps} steps, {torch.get_num_threads()} threads"
          + (f", data pipeline with {args.workers} workers" if args.pipeline else ", precomputed pairs"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
