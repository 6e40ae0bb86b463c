"""``hift train``: train HiFT from a preset or YAML config, on one CPU/GPU or many (torchrun)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from hift.errors import InputError

EPILOG = """\
examples:
  hift train --config cpu_smoke --out runs/smoke            # tiny offline run on the CPU
  hift train --config hift_alexnet_paper --set data.sources.0.root=/data/vid/crop511 ...
  hift train --config my_run.yaml --resume                  # continue from OUT/checkpoints/latest.pt
  torchrun --nproc_per_node 2 -m hift.cli.main train --config hift_alexnet_paper   # DDP, 2 GPUs

presets: hift_alexnet_paper (published schedule), hift_effnet_lite0_shared, cpu_smoke.
batch_size is the GLOBAL batch over all processes (published: 220 = 2 GPUs x 110).
"""


def add_parser(subparsers):
    parser = subparsers.add_parser(
        "train", help="train a HiFT model (presets or YAML; torchrun for several GPUs)",
        description="Train HiFT. Writes OUT/config.yaml, OUT/train_log.csv, OUT/validation.csv, "
                    "OUT/checkpoints/{latest,best,epoch_NNN}.pt and OUT/tensorboard/.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True, metavar="PRESET_OR_YAML",
                        help="a preset name (hift_alexnet_paper, hift_effnet_lite0_shared, cpu_smoke) or a YAML file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config value, e.g. --set batch_size=32 --set data.sources.0.root=/data "
                             "(values are YAML; repeatable)")
    parser.add_argument("--resume", nargs="?", const="", default=None, metavar="CKPT",
                        help="continue a run: from CKPT, or without a value from OUT/checkpoints/latest.pt")
    parser.add_argument("--out", help="output folder (default: out_dir of the config)")
    parser.add_argument("--device", help="auto (this process's GPU when CUDA is present), cpu or cuda")
    parser.add_argument("--threads", type=int, help="CPU threads for PyTorch and OpenCV (per process)")
    parser.add_argument("--max-steps", type=int, help="stop after this many steps in total (smoke tests, benchmarks)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar (logs only)")
    return parser


def run(args) -> int:
    from hift.cli.common import set_threads
    from hift.training.config import load_train_config, resolve_config_path
    from hift.training.distributed import cleanup, init_distributed
    from hift.training.loop import Trainer, format_summary

    set_threads(args.threads)
    overrides = list(args.overrides)
    if args.out:
        overrides.append(f"out_dir={args.out}")
    if args.device:
        overrides.append(f"device={args.device}")
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise InputError(f"--max-steps must be at least 1, got {args.max_steps}")
        overrides.append(f"max_steps={args.max_steps}")
    if args.no_progress:
        overrides.append("log.progress=false")
    config_path = resolve_config_path(args.config)
    config = load_train_config(args.config, overrides)
    # Relative data paths: from the folder of a user's YAML file, from the current directory for presets.
    from hift.config import preset_path

    is_preset = config_path.resolve().parent == preset_path("cpu_smoke").resolve().parent
    base_dir = Path.cwd() if is_preset else config_path.resolve().parent

    context = init_distributed(config.device)
    logging.basicConfig(level=logging.INFO if context.is_main else logging.WARNING,
                        format=f"%(levelname)s [rank {context.rank}] %(name)s: %(message)s", stream=sys.stderr)
    try:
        trainer = Trainer(config, base_dir=base_dir, context=context)
        if args.resume is not None:
            checkpoint = Path(args.resume) if args.resume else trainer.checkpoint_dir / "latest.pt"
            if not checkpoint.is_file():
                raise InputError(f"{checkpoint}: no checkpoint to resume from")
            trainer.resume(checkpoint)
            if context.is_main:
                print(f"hift train: resuming {checkpoint} at step {trainer.step} (epoch {trainer.epoch}, "
                      f"batch {trainer.batch_in_epoch})", file=sys.stderr)
        summary = trainer.train()
    finally:
        cleanup(context)
    if context.is_main:
        print(format_summary(summary))
    return 0
