#!/usr/bin/env python
"""The distillation gap of HiFT checkpoints: agreement with the teacher NanoTrack v3, no labels.

usage, from the repository root (../shared beside it):
    PYTHONPATH=src python scripts/distill_gap.py CKPT [CKPT ...] [--pairs 256] [--param lr=0.15]
        [--json gap.json] [--teacher-boxes selection/teacher_boxes.npz] [--threads 1] [--split FILE]
        [--size-response 256]

Per checkpoint, one line: pairs seen in training; on held-out pairs (positive pairs of the
selection sequences Biker, S0310, BMX3, Gull1, splits/nanotrack_v3_selection_sequences.txt, cut as
training pairs are, a fixed seed) the mean and median IoU of the student's best-cell box with the
teacher's, the mean score-map correlation and the mean log ratios of the student's box width and
height to the teacher's; tracking with the teacher's boxes as the reference
(success AUC, hift convention) on those four sequences and on the 8 synthetic validation clips.
With --size-response N, the size response on the first N held-out pairs (how the best-cell
box follows a search crop stretched along x or y; 1 follows it, 0 ignores it), the teacher's first.
The teacher's boxes are computed once and kept in --teacher-boxes. Nothing of DTB70 or any
benchmark is read. (hift.evaluation.agreement has the definitions.)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

SELECTION = ("Biker", "S0310", "BMX3", "Gull1")
SPLIT = Path("src/hift/configs/splits/nanotrack_v3_selection_sequences.txt")


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--shared", type=Path, default=Path("../shared"), help="the shared data folder")
    parser.add_argument("--pairs", type=int, default=256, help="held-out pairs (default 256)")
    parser.add_argument("--seed", type=int, default=12345, help="the held-out pairs' seed")
    parser.add_argument("--split", type=Path, default=SPLIT,
                        help="the sequences the pairs are cut from (default: the selection sequences; "
                             "src/hift/configs/splits/nanotrack_v3_train_sequences.txt measures agreement "
                             "on the training sequences, for comparison)")
    parser.add_argument("--frames", type=int, default=0, help="frames per real clip (0: all)")
    parser.add_argument("--no-tracking", action="store_true", help="pairs only")
    parser.add_argument("--size-response", type=int, default=0, metavar="N",
                        help="also the size response on the first N held-out pairs (0: not measured)")
    parser.add_argument("--param", action="append", default=[], metavar="K=V", help="student tracker parameter")
    parser.add_argument("--teacher-boxes", type=Path, default=Path("selection/teacher_boxes.npz"))
    parser.add_argument("--json", type=Path, help="append one JSON line per checkpoint to this file")
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args(argv)


def parse_params(items):
    import yaml

    params = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            sys.exit(f"distill_gap: --param {item!r} is not K=V")
        params[key] = yaml.safe_load(value)
    return params


def clips(args):
    from hift.evaluation.agreement import sequence_clips, synthetic_clips

    return {"real": sequence_clips(args.shared / "data/train/sequences", SELECTION, args.frames),
            "synthetic": synthetic_clips()}


def teacher_boxes(args, teacher_file, all_clips):
    """The teacher's boxes per clip, from --teacher-boxes when it holds every clip."""
    from hift.evaluation.agreement import track_clip
    from hift.io.atomic import atomic_path
    from hift.tracking.nanotrack_v3 import NanoTrackV3Tracker

    names = [c.name for group in all_clips.values() for c in group]
    key = f"frames{args.frames}"
    if args.teacher_boxes.is_file():
        stored = dict(np.load(args.teacher_boxes))
        if all(f"{key}/{n}" in stored for n in names):
            return {n: stored[f"{key}/{n}"] for n in names}
    boxes = {c.name: track_clip(NanoTrackV3Tracker(teacher_file), c) for group in all_clips.values() for c in group}
    args.teacher_boxes.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.teacher_boxes) as tmp:
        with open(tmp, "wb") as stream:
            np.savez(stream, **{f"{key}/{n}": b for n, b in boxes.items()})
    return boxes


def pairs_seen(checkpoint):
    from hift.io.checkpoint import read_checkpoint

    data = read_checkpoint(checkpoint)
    config = data.get("train_config") or {}
    return int(data.get("step", 0)) * int(config.get("batch_size", 0))


def gap_of(checkpoint, args, teacher_maps, teacher_cache, params, all_clips, reference, response_batches):
    from hift.evaluation.agreement import (
        held_out_pair_batches, hift_maps, pair_agreement, size_response, tracking_agreement,
    )
    from hift.io.checkpoint import load_model
    from hift.tracking.tracker import HiFTTracker

    model = load_model(checkpoint).eval()
    batches = held_out_pair_batches(args.shared / "data/train/sequences", args.split, args.pairs, args.seed)
    row = {"checkpoint": str(checkpoint), "pairs_seen": pairs_seen(checkpoint), "split": args.split.stem,
           **pair_agreement(hift_maps(model), teacher_maps, batches, teacher_cache).summary()}
    if response_batches:
        row["size_response"] = size_response(hift_maps(model), response_batches)
    if reference is not None:
        def make():
            return HiFTTracker.from_checkpoint(checkpoint, device="cpu", **params)

        for group, group_clips in all_clips.items():
            aucs = tracking_agreement(make, reference, group_clips)
            row[f"track_{group}"] = float(np.mean(list(aucs.values())))
            row[f"track_{group}_clips"] = aucs
    return row


def format_response(response):
    return (f"size response: width follows x {response['width_follows_x']:.2f}, height follows y "
            f"{response['height_follows_y']:.2f} (cross {response['height_follows_x']:+.2f} / "
            f"{response['width_follows_y']:+.2f})")


def format_row(row):
    line = (f"{row['checkpoint']}: {row['pairs_seen']} pairs seen; {row['pairs']} pairs of {row['split']}: box IoU mean "
            f"{row['iou_mean']:.3f} median {row['iou_median']:.3f} (>0.5: {row['iou_above_0.5']:.2f}), "
            f"score correlation mean {row['correlation_mean']:.3f}, log width / height ratio to the teacher's "
            f"{row['log_width_ratio_mean']:+.3f} / {row['log_height_ratio_mean']:+.3f}")
    if "size_response" in row:
        line += "; " + format_response(row["size_response"])
    if "track_real" in row:
        line += f"; tracking AUC vs teacher: real {row['track_real']:.3f}, synthetic {row['track_synthetic']:.3f}"
    return line


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    from hift.evaluation.agreement import nanotrack_v3_maps
    from hift.models.backbones.mobilenetv3 import read_nanotrack_v3_state
    from hift.models.nanotrack import nanotrack_v3_from_state

    teacher_file = args.shared / "peers/nanotrack_v3/nanotrackv3_state_dict.pt"
    teacher = nanotrack_v3_from_state(read_nanotrack_v3_state(str(teacher_file)), str(teacher_file))
    params = parse_params(args.param)
    all_clips = None if args.no_tracking else clips(args)
    reference = None if all_clips is None else teacher_boxes(args, teacher_file, all_clips)
    response_batches = []  # cut once: the teacher and every checkpoint are stretched on the same pairs
    if args.size_response:
        from hift.evaluation.agreement import held_out_pair_batches, size_response

        response_batches = list(held_out_pair_batches(args.shared / "data/train/sequences", args.split,
                                                      args.size_response, args.seed))
        response = size_response(nanotrack_v3_maps(teacher), response_batches)
        print(f"teacher {teacher_file}: {format_response(response)}", flush=True)
    teacher_cache = []  # the pairs are re-cut per checkpoint (the same seed, so the same pairs); the teacher runs once
    for checkpoint in args.checkpoints:
        row = gap_of(checkpoint, args, nanotrack_v3_maps(teacher), teacher_cache, params, all_clips, reference,
                     response_batches)
        print(format_row(row), flush=True)
        if args.json:
            with open(args.json, "a") as stream:
                stream.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    from hift.errors import HiftError

    try:
        sys.exit(main())
    except HiftError as error:
        sys.exit(f"distill_gap: {error}")
