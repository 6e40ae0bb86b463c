"""``hift prepare``: build a pysot-style crop511 cache (crops + train.json) from a raw dataset."""

from __future__ import annotations

import argparse

from hift.cli.vocabulary import CommaList, deprecated_flag
from hift.data.prepare import DATASETS, DATASETS_WITHOUT_SPLITS, SETTINGS_FILE, prepare
from hift.errors import InputError


def add_parser(subparsers):
    parser = subparsers.add_parser(
        "prepare", help="build crop511 training caches from raw VID/COCO/GOT-10k/YouTube-BB/LaSOT",
        description="Crop every annotated target to 511x511 with context (pysot's par_crop) and write "
                    "OUT/crop511/<video>/<frame>.<track>.x.jpg plus OUT/train.json. Re-running into the same OUT "
                    "keeps finished crops and adds to OUT/train.json (videos of earlier runs stay listed, so a "
                    f"--limit run never shrinks it); OUT/{SETTINGS_FILE} records the crop settings, and a re-run "
                    "with another dataset, --instance-size or --quality is refused (use another --out).")
    parser.add_argument("dataset", choices=DATASETS, help="raw dataset layout")
    parser.add_argument("--root", required=True, metavar="DIR",
                        help="raw dataset folder (ILSVRC2015, COCO, GOT-10k train, YouTube-BB, LaSOT)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (gets crop511/ and train.json)")
    parser.add_argument("--workers", type=int, default=0, metavar="N",
                        help="processes (default 0 = all CPUs; 1 = no multiprocessing)")
    parser.add_argument("--instance-size", type=int, default=511, help="side of the cached crops (default 511)")
    parser.add_argument("--quality", type=int, default=95, help="JPEG quality (default 95)")
    parser.add_argument("--splits", action=CommaList, metavar="A,B", help="splits to include, comma-separated "
                        "(vid: train; coco: train2017; ytbb: yt_bb_detection_train; "
                        f"{' and '.join(DATASETS_WITHOUT_SPLITS)} have none)")
    parser.add_argument("--limit", type=int, default=None, metavar="N",
                        help="only the first N videos, N >= 1, for a quick check (default: all)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--no-progress", dest="quiet", action=deprecated_flag("--quiet"), help=argparse.SUPPRESS)
    return parser


def run(args) -> int:
    from hift.io.guard import guard_command

    guard_command("prepare", args)
    if args.instance_size < 127:
        raise InputError(f"--instance-size {args.instance_size}: must be at least 127")
    if not 1 <= args.quality <= 100:
        raise InputError(f"--quality {args.quality}: must be 1..100")
    summary = prepare(args.dataset, args.root, args.out, workers=args.workers, instance_size=args.instance_size,
                      quality=args.quality, splits=args.splits, limit=args.limit, progress=not args.quiet)
    print(summary.line(args.dataset))
    return 0
