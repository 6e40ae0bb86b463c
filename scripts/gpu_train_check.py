"""Train the paper preset for a fixed number of steps on the shared data, AMP off and on.

    python scripts/gpu_train_check.py --steps 300                 # on a GPU (device auto)
    python scripts/gpu_train_check.py --steps 2 --batch-size 2 --device cpu   # the CPU smoke test

The training is ``hift_alexnet_paper`` (its schedule, loss and published semantics) with the data
sources replaced by the real photos and sequences under ``--data`` (``shared/data``; nothing is
downloaded) and no validation. Each run starts from the same seed. For each run it prints the
pairs/s of the steps after the first ``--warmup`` (the data loader included), and the loss of a
fixed probe batch (the first global batch) before and after training, term by term (same dropout
masks, BatchNorm statistics restored); its total must fall. From a random backbone (no ImageNet
weights in shared/data) the classification terms fall first while the IoU term is noisy, so use
at least a few hundred steps of the published batch; the AMP run's speed is also given as a ratio to the float32 run. Exit status 1
when the probe loss does not fall in some run. ``--json`` writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def shared_sources(data: Path) -> str:
    """The --set value replacing the paper preset's crop511 sources by shared/data's."""
    images, sequences = data / "train" / "images", data / "train" / "sequences"
    return ("data.sources=["
            f"{{kind: image_boxes, name: photos, annotation: {images / 'annotations.json'}}}, "
            f"{{kind: images, name: imagenet_sample, annotation: {data / 'train' / 'imagenet_sample' / 'index.json'}}}, "
            f"{{kind: sequences, name: sequences, root: {sequences}, frame_range: 30}}]")


def probe_loss(trainer, batch) -> dict:
    """Loss terms of ``batch`` in training mode with fixed dropout draws; BatchNorm buffers kept."""
    from hift.training.loss import hift_loss

    buffers = {k: v.clone() for k, v in trainer.model.named_buffers()}
    with torch.no_grad(), torch.random.fork_rng(devices=[trainer.device] if trainer.device.type == "cuda" else []):
        torch.manual_seed(0)
        with torch.autocast(device_type=trainer.device.type, dtype=torch.float16, enabled=trainer.use_amp):
            outputs = trainer.model(batch["template"], batch["search"])
        terms = hift_loss(outputs, batch, trainer.loss_weights, trainer.config.loss.box_loss, trainer.loss_semantics)
        loss = {k: float(v) for k, v in terms.items()}
    with torch.no_grad():
        for name, value in trainer.model.named_buffers():
            value.copy_(buffers[name])
    return loss


def run_once(args, amp: bool, out: Path) -> dict:
    from hift.training.config import load_train_config
    from hift.training.loop import Trainer

    sets = [shared_sources(args.data.resolve()), f"batch_size={args.batch_size}",
            f"chunk_pairs={min(110, args.batch_size)}" if args.batch_size % min(110, args.batch_size) == 0 else "chunk_pairs=0",
            f"data.samples_per_epoch={args.batch_size * (args.steps + 1)}", f"num_workers={args.workers}",
            f"amp={str(amp).lower()}", f"device={args.device}", "validation.enabled=false", "checkpoint.every_steps=0",
            "checkpoint.keep_epochs=false", "log.tensorboard=false", f"log.progress={str(not args.quiet).lower()}",
            f"out_dir={out}", *args.set]
    config = load_train_config("hift_alexnet_paper", sets)
    times = []
    trainer = Trainer(config, base_dir=REPO, on_step=lambda t, losses: times.append(time.perf_counter()))
    dataset = trainer.dataset
    from torch.utils.data import default_collate

    probe = default_collate([dataset[(0, k)] for k in range(trainer.local_batch)])
    probe = trainer._to_device({k: v for k, v in probe.items() if isinstance(v, torch.Tensor)})
    before = probe_loss(trainer, probe)
    if trainer.device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    trainer.train(max_steps=args.steps)
    if trainer.device.type == "cuda":
        torch.cuda.synchronize()
    after = probe_loss(trainer, probe)
    warm = min(args.warmup, len(times) - 1)
    timed = times[warm:] if len(times) > 1 else times
    first = times[warm - 1] if warm > 0 else start
    rate = len(timed) * args.batch_size / max(timed[-1] - first, 1e-9) if timed else float("nan")
    return {"amp": trainer.use_amp, "device": str(trainer.device), "steps": trainer.step, "pairs_per_s": rate,
            "probe_loss_before": before["total"], "probe_loss_after": after["total"], "loss_fell": after["total"] < before["total"],
            "probe_terms_before": before, "probe_terms_after": after,
            "first_step_loss": trainer.history[0]["total"], "last_step_loss": trainer.history[-1]["total"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=220, help="global batch (published 220)")
    parser.add_argument("--warmup", type=int, default=5, help="steps left out of the timing")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--workers", type=int, default=8)
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more config overrides")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if not (args.data / "train").is_dir():
        print(f"gpu_train_check: {args.data}/train not found (the shared data folder)", file=sys.stderr)
        return 2
    torch.backends.cudnn.benchmark = True
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for amp in (False, True):
            results.append(run_once(args, amp, Path(tmp) / f"amp_{amp}"))
    for r in results:
        print(f"amp {'on ' if r['amp'] else 'off'} ({r['device']}): {r['steps']} steps, {r['pairs_per_s']:.1f} pairs/s, "
              f"probe loss {r['probe_loss_before']:.4f} -> {r['probe_loss_after']:.4f} ("
              + ", ".join(f"{k} {r['probe_terms_before'][k]:.3f} -> {r['probe_terms_after'][k]:.3f}"
                          for k in ("cls1", "cls2", "iou")) + ")"
              f"{'' if r['loss_fell'] else '  (DID NOT FALL)'}")
    ratio = results[1]["pairs_per_s"] / results[0]["pairs_per_s"]
    print(f"AMP on / off speed ratio: {ratio:.2f}" + ("" if results[1]["amp"] else " (AMP needs CUDA: both runs float32)"))
    if args.json:
        args.json.write_text(json.dumps({"runs": results, "amp_speed_ratio": ratio}, indent=2))
    return 0 if all(r["loss_fell"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
