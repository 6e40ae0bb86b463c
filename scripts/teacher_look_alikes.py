#!/usr/bin/env python
"""Where the teacher NanoTrack v3 scores what the ground truth says is not the target.

usage, from the repository root (../shared beside it):
    PYTHONPATH=src python scripts/teacher_look_alikes.py [--pairs 256] [--distractor-centre 0 1]
        [--seed 7] [--threads 1]

On training pairs of the distillation preset as step 2 of MODEL.md's recipe cuts them (scale
jitter 0.35, the real sequences' frame range 100; data seed --seed, not one a run trains on), for
each value of ``data.distractor_centre``, one line: the negative pairs among them; the share of
the teacher's score mass that lies outside the target box on the positive pairs (what
``distillation.label_gate`` removes); the share of positive pairs with a cell outside the box that
the teacher scores above 0.5; and the share of negative pairs with any cell above 0.5.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared", type=Path, default=Path("../shared"), help="the shared data folder")
    parser.add_argument("--pairs", type=int, default=256, help="pairs per value (default 256)")
    parser.add_argument("--distractor-centre", type=float, nargs="+", default=[0.0, 1.0],
                        help="values of data.distractor_centre (default 0 1)")
    parser.add_argument("--seed", type=int, default=7, help="the pairs' data seed (default 7)")
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args()


def main():
    args = parse_args()
    torch.set_num_threads(args.threads)
    from hift.data.pairs import build_pair_dataset
    from hift.models.grid import GRID_SIZE
    from hift.training.config import load_train_config
    from hift.training.distill import Distiller, gate_by_label

    shared = args.shared.resolve()
    teacher = Distiller(str(shared / "peers" / "nanotrack_v3" / "nanotrackv3_state_dict.pt"), 1.0, 1.0,
                        torch.device("cpu"))
    train = shared / "data" / "train"
    for value in args.distractor_centre:
        config = load_train_config("hift_distill_nanotrack_v3", [
            f"data.seed={args.seed}", "data.search.scale=0.35", "data.sources.2.frame_range=100",
            f"data.distractor_centre={value}", f"data.samples_per_epoch={args.pairs}",
            f"data.sources.0.annotation={train / 'images' / 'annotations.json'}",
            f"data.sources.1.annotation={train / 'imagenet_sample' / 'index.json'}",
            f"data.sources.2.root={train / 'sequences'}"])
        dataset = build_pair_dataset(config.data, Path.cwd())
        pairs = [dataset[i] for i in range(args.pairs)]
        batch = {k: torch.as_tensor(np.stack([p[k] for p in pairs])) for k in ("template", "search", "bbox", "negative")}
        score = teacher.targets(batch)["score"].flatten(1)
        outside = score - gate_by_label(score.view(-1, 1, GRID_SIZE, GRID_SIZE), batch["bbox"], batch["negative"]).flatten(1)
        negative = batch["negative"] > 0.5
        positive = ~negative
        print(f"distractor_centre {value:g}: {int(negative.sum())} of {args.pairs} pairs negative; "
              f"teacher's score mass outside the box on positives {float(outside[positive].sum() / score[positive].sum()):.3f}; "
              f"positives with an outside cell above 0.5 {float((outside[positive].max(1).values > 0.5).float().mean()):.3f}; "
              f"negatives with a cell above 0.5 {float((score[negative].max(1).values > 0.5).float().mean()):.3f}")


if __name__ == "__main__":
    main()
