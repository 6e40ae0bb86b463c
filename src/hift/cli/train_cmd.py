"""``hift train``: train HiFT from a preset or YAML config, on one CPU/GPU or many (torchrun)."""

from __future__ import annotations

import argparse
import logging
import sys
import textwrap
from pathlib import Path

from hift.cli.vocabulary import deprecated_flag
from hift.errors import InputError

EPILOG = """\
examples:
  hift train --config cpu_smoke --out runs/smoke            # tiny offline run on the CPU
  hift train --config hift_alexnet_paper --set data.sources.0.root=/data/vid/crop511 ...
  hift train --out runs/smoke --resume                      # continue from OUT/checkpoints/latest.pt
  hift train --out runs/smoke --resume --set epochs=40      # ... and train for more epochs
  torchrun --nproc_per_node 2 -m hift train --config hift_alexnet_paper   # DDP, 2 GPUs

{presets}
batch_size is the GLOBAL batch over all processes (published: 220 = 2 GPUs x 110).
"""


def preset_names():
    """The presets shipped in the package's configs folder, by name."""
    from hift.config import preset_path

    return sorted(path.stem for path in preset_path("cpu_smoke").parent.glob("*.yaml"))


def add_parser(subparsers):
    parser = subparsers.add_parser(
        "train", help="train a HiFT model (presets or YAML; torchrun for several GPUs)",
        description="Train HiFT. Writes OUT/config.yaml, OUT/train_log.csv, OUT/validation.csv, "
                    "OUT/checkpoints/{latest,best,epoch_NNN}.pt and OUT/tensorboard/.",
        epilog=EPILOG.format(presets=textwrap.fill("presets (hift/configs): " + ", ".join(preset_names()) + ".",
                                                   width=100, subsequent_indent="  ")), formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", metavar="PRESET_OR_YAML",
                        help="a preset name (listed below) or a YAML file; "
                             "with --resume the run's own OUT/config.yaml is used (this only gives its out_dir)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config value, e.g. --set batch_size=32 --set data.sources.0.root=/data "
                             "(values are YAML; repeatable)")
    parser.add_argument("--resume", nargs="?", const="", default=None, metavar="CKPT",
                        help="continue the run in OUT with its own OUT/config.yaml (--set on top: epochs, max_steps, "
                             "log.*, checkpoint.*, validation.enabled, validation.every_epochs, device and workers "
                             "may change), from CKPT (a checkpoint of this run) or OUT/checkpoints/latest.pt")
    parser.add_argument("--overwrite", action="store_true",
                        help="start a new run in an OUT that holds one (its log, checkpoints and config are removed)")
    parser.add_argument("--out", metavar="DIR", help="output folder (default: out_dir of the config)")
    parser.add_argument("--device", help="auto (this process's GPU when CUDA is present), cpu or cuda")
    parser.add_argument("--threads", type=int, help="CPU threads for PyTorch and OpenCV (per process)")
    parser.add_argument("--max-steps", type=int, help="stop after this many steps in total (smoke tests, benchmarks)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar (logs and the summary only)")
    parser.add_argument("--no-progress", dest="quiet", action=deprecated_flag("--quiet"), help=argparse.SUPPRESS)
    parser.add_argument("--dry-run", action="store_true",
                        help="print the resolved config and the learning rate applied in every epoch, then exit "
                             "(reads no data, builds no model)")
    return parser


RUN_FILES = ("config.yaml", "train_log.csv", "validation.csv", "checkpoints", "tensorboard")


def _resumed_config(args, overrides):
    """The run's own OUT/config.yaml with ``--set`` on top; refuses changes a resume cannot make."""
    import yaml

    from hift.config import to_dict
    from hift.errors import ConfigError
    from hift.training.config import (
        apply_overrides, config_differences, is_resumable_change, load_train_config, train_config_from_dict,
    )

    if args.out:
        out_dir = Path(args.out)
    elif args.config:
        out_dir = Path(load_train_config(args.config, args.overrides).out_dir)
    else:
        raise InputError("--resume needs --out RUN_FOLDER (or --config, whose out_dir names the run)")
    stored_path = out_dir / "config.yaml"
    if not stored_path.is_file():
        if not args.config:
            raise InputError(f"{stored_path}: no such file, so {out_dir} holds no run to resume (give --config too "
                             "for a run written without one)")
        return load_train_config(args.config, overrides), out_dir, ""
    try:
        stored = yaml.safe_load(stored_path.read_text()) or {}
    except (OSError, yaml.YAMLError) as error:
        raise ConfigError(f"{stored_path}: cannot be read as the run's config ({str(error).splitlines()[0]})") from None
    if isinstance(stored, dict) and isinstance(stored.get("model"), dict):
        from hift.io.checkpoint import stored_model_config

        stored["model"] = stored_model_config(stored["model"], f"{stored_path}: model")
    stored_config = train_config_from_dict(stored, where=str(stored_path))
    config = train_config_from_dict(apply_overrides(stored, overrides), where=f"{stored_path} with --set")
    changes = [(key, old, new) for key, old, new in config_differences(to_dict(stored_config), to_dict(config))
               if key != "out_dir"]
    refused = [c for c in changes if not is_resumable_change(c[0])]
    if refused:
        key, old, new = refused[0]
        raise ConfigError(f"--resume: {key} cannot change in a resumed run ({stored_path} has {old!r}, asked "
                          f"{new!r}); train a new run with another --out (or --overwrite)")
    named = ", ".join(f"{key} {old!r} -> {new!r}" for key, old, new in changes) or "no changes"
    return config, out_dir, named


def _refuse_existing_run(out_dir: Path, overwrite: bool) -> None:
    """A new run into a folder that holds one would mix their logs and overwrite its checkpoints.
    A folder whose run stopped before its first checkpoint holds nothing to resume: a new run
    replaces its files (and says so)."""
    import shutil

    present = [name for name in RUN_FILES if (out_dir / name).exists()]
    if not present:
        return
    checkpoints = out_dir / "checkpoints"
    unfinished = not (checkpoints.is_dir() and any(checkpoints.glob("*.pt")))
    if unfinished and not overwrite:
        print(f"hift train: {out_dir} holds a run that stopped before its first checkpoint "
              f"({', '.join(present)}); a new run replaces it", file=sys.stderr)
    if not overwrite and not unfinished:
        raise InputError(f"{out_dir}: holds a training run ({', '.join(present)}); continue it with --resume, "
                         "or train into a fresh --out (--overwrite replaces it)")
    for name in present:
        path = out_dir / name
        shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()


def _hold_run_folder(out_dir: Path, create: bool):
    """An exclusive advisory lock on ``out_dir`` (its descriptor, to be closed when the run ends; None
    where the system has none, or the folder is missing and not to be created): a second ``hift train``
    into the same folder would mix logs and remove the files of a run that has not reached its
    first checkpoint."""
    import os

    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks on folders
        return None
    if not create and not out_dir.is_dir():
        return None
    out_dir.mkdir(parents=True, exist_ok=True)
    descriptor = os.open(out_dir, os.O_RDONLY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(descriptor)
        raise InputError(f"{out_dir}: another hift train is running in this folder") from None
    return descriptor  # closing it releases the lock


def _cli_overrides(args) -> list:
    """``--set`` values, then the options that stand for config keys (``--out``, ``--device``, ...)."""
    overrides = list(args.overrides)
    if args.out:
        overrides.append(f"out_dir={args.out}")
    if args.device:
        overrides.append(f"device={args.device}")
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise InputError(f"--max-steps must be at least 1, got {args.max_steps}")
        overrides.append(f"max_steps={args.max_steps}")
    if args.quiet:
        overrides.append("log.progress=false")
    return overrides


def _run_config(args, overrides):
    """(config, out_dir, where it came from, the changes of a resume) for this command, checked."""
    from hift.training.config import check_train_config, load_train_config, with_absolute_paths

    if args.resume is not None and args.overwrite:
        raise InputError("--resume continues the run in OUT, --overwrite replaces it: give one")
    changes = ""
    if args.resume is not None:
        config, out_dir, changes = _resumed_config(args, overrides)
        where = f"{out_dir / 'config.yaml'} with --set"
    else:
        if not args.config:
            raise InputError("--config PRESET_OR_YAML is required (or --resume to continue the run in --out)")
        config = load_train_config(args.config, overrides)
        out_dir, where = Path(config.out_dir), f"{args.config} with --set"
    check_train_config(config, where if args.overrides else where[: -len(" with --set")])
    if args.resume is None:
        # the run's config.yaml and checkpoints name its data absolutely: a resume from any folder reads the same files
        config = with_absolute_paths(config, _base_dir(args))
    return config, out_dir, changes


def _base_dir(args) -> Path:
    """Where relative data paths start: the folder of a user's YAML file; the current directory for
    presets and for a resumed run's own config.yaml."""
    from hift.config import preset_path
    from hift.training.config import resolve_config_path

    config_path = resolve_config_path(args.config) if args.config else None
    is_preset = config_path is None or config_path.resolve().parent == preset_path("cpu_smoke").resolve().parent
    return Path.cwd() if is_preset else config_path.resolve().parent


def _resume(trainer, args, out_dir: Path, changes: str, is_main: bool) -> bool:
    """Restore the checkpoint of ``--resume``; False (with a note) when the run is already finished."""
    config = trainer.config
    checkpoint = Path(args.resume) if args.resume else trainer.checkpoint_dir / "latest.pt"
    if not checkpoint.is_file():
        raise InputError(f"{checkpoint}: no checkpoint to resume from")
    trainer.resume(checkpoint)
    goal = trainer.step_goal(config.max_steps)
    if trainer.step >= goal:
        if is_main:
            # a run cut short by its step limit goes on by lifting the limit, not by more epochs
            how = (f"--resume --max-steps N with N > {trainer.step} (or --set max_steps=0 for all "
                   f"{config.epochs} epochs)" if goal < trainer.planned_steps
                   else f"--resume --set epochs=N with N > {config.epochs}")
            print(f"hift train: {out_dir} is finished: step {trainer.step} of {goal}, epoch {trainer.epoch} "
                  f"of {config.epochs}; to train on, {how}", file=sys.stderr)
        return False
    if is_main:
        print(f"hift train: resuming {checkpoint} at step {trainer.step} (epoch {trainer.epoch}, "
              f"batch {trainer.batch_in_epoch}) with {out_dir / 'config.yaml'}; {changes or 'no changes'}",
              file=sys.stderr)
    return True


def _train(args, config, out_dir: Path, changes: str, context):
    """Build the trainer (and resume it), train until done or stopped; returns (trainer, summary),
    summary None when a resumed run had nothing left to do."""
    from hift.io.signals import StopRequest
    from hift.training.loop import Trainer

    import os

    lock = _hold_run_folder(out_dir, create=args.resume is None) if context.is_main else None
    try:
        if args.resume is None and context.is_main:
            _refuse_existing_run(out_dir, args.overwrite)
        trainer = Trainer(config, base_dir=_base_dir(args), context=context)
        if args.resume is not None and not _resume(trainer, args, out_dir, changes, context.is_main):
            return trainer, None
        trainer.stop = StopRequest()
        with trainer.stop:
            return trainer, trainer.train()
    finally:
        if lock is not None:
            os.close(lock)


def _what_the_checkpoint_holds(summary) -> str:
    held = summary.get("checkpoint_step")
    if held == summary["steps"]:
        return f"{summary['checkpoint']} holds it: the same command with --resume continues"
    if held is None:
        return "no checkpoint holds a step of this run yet: the same command starts it again"
    return f"{summary['checkpoint']} holds step {held}: the same command with --resume continues from there"


def run(args) -> int:
    from hift.cli.common import set_threads
    from hift.training.distributed import cleanup, init_distributed
    from hift.io.guard import guard_command, guard_train
    from hift.training.loop import format_summary

    guard_command("train", args)
    set_threads(args.threads)
    config, out_dir, changes = _run_config(args, _cli_overrides(args))
    guard_train(args, config, out_dir, _base_dir(args))  # the data folders, weights and cache the config names
    if args.dry_run:
        from hift.training.config import config_to_yaml
        from hift.training.schedule import format_schedule

        print(config_to_yaml(config) + format_schedule(config.schedule, config.epochs))
        return 0
    context = init_distributed(config.device)
    logging.basicConfig(level=logging.INFO if context.is_main else logging.WARNING,
                        format=f"%(levelname)s [rank {context.rank}] %(name)s: %(message)s", stream=sys.stderr)
    try:
        trainer, summary = _train(args, config, out_dir, changes, context)
    finally:
        cleanup(context)
    if summary is None:
        return 0
    if summary.get("stopped_by"):
        if context.is_main:
            print(f"hift train: interrupted by {summary['stopped_by']} at step {summary['steps']}; "
                  f"{_what_the_checkpoint_holds(summary)}", file=sys.stderr)
        return trainer.stop.exit_code if trainer.stop.requested else 130
    if context.is_main:
        print(format_summary(summary))
    return 0
