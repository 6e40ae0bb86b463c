"""``hift demo``: the default model on a sample clip (generated, with known ground truth) or yours."""

from __future__ import annotations

import sys
from pathlib import Path

from hift.errors import InputError

SAMPLE_SEED = 20211011  # ICCV 2021; any fixed seed gives the same clip on every machine
SAMPLE_FRAMES = 90
SAMPLE_SIZE = (240, 320)


def add_parser(subparsers):
    from hift.cli.common import add_tracker_param_argument

    parser = subparsers.add_parser(
        "demo", help="run the shipped model offline on a sample clip or your video",
        description="Track with the default model. Without --source, a sample clip with known ground truth is "
                    "generated; writes an annotated MP4, the boxes and (with ground truth) success/precision plots.")
    parser.add_argument("--source", help="video file or folder of frames (default: a generated sample clip)")
    parser.add_argument("--init", metavar="X,Y,W,H", help="initial box (required with --source unless the folder "
                        "has a groundtruth.txt / groundtruth_rect.txt beside its frames)")
    parser.add_argument("--out", default="hift_demo", help="output folder (default: ./hift_demo)")
    parser.add_argument("--weights", help="checkpoint instead of the shipped model")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda")
    parser.add_argument("--threads", type=int, help="CPU threads")
    parser.add_argument("--backend", default="fused", help="fused (default; the exact fast path), eager, onnxruntime or int8")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_tracker_param_argument(parser)
    return parser


def _ground_truth_beside(folder: Path):
    from hift.evaluation.results import read_boxes

    for candidate in (folder / "groundtruth.txt", folder / "groundtruth_rect.txt",
                      folder.parent / "groundtruth.txt", folder.parent / "groundtruth_rect.txt"):
        if candidate.is_file():
            return read_boxes(candidate, warn_nan=False), candidate  # NaN: target absent, usual in benchmarks
    return None, None


def _init_from_ground_truth(ground_truth, where):
    """The first ground-truth box, or an InputError naming ``where``:1 when it cannot start a tracker."""
    import numpy as np

    first = ground_truth[0]
    if np.any(np.isnan(first)) or not (first[2] > 0 and first[3] > 0):
        raise InputError(f"{where}:1: the first ground-truth box {tuple(float(v) for v in first)} cannot "
                         "start the tracker (NaN or empty); pass --init X,Y,W,H")
    return tuple(float(v) for v in first)


def short_name(source: str) -> str:
    """What plots and their files call a source: the sequence folder's name for ``.../Gull2/img``
    (or ``.../Gull2``), a video's name without its suffix; never the whole path."""
    path = Path(source)
    if path.name.lower() in ("img", "imgs", "images", "frames") and path.parent.name:
        return path.parent.name
    return path.stem if path.suffix else (path.name or str(source))


def run(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from hift.cli.common import build_hift_tracker, set_threads
    from hift.evaluation.conventions import score_sequence
    from hift.evaluation.report import Report, TrackerScores
    from hift.io.atomic import write_text_atomic
    from hift.io.frames import FrameSource
    from hift.io.video import AnnotatedVideoWriter
    from hift.tracking.boxes import parse_box
    from hift.tracking.run import format_boxes, run_tracker

    from hift.evaluation.results import warnings_to_stderr
    from hift.io.atomic import ensure_folder

    from hift.io.guard import guard_command
    guard_command("demo", args)
    set_threads(args.threads)
    out = Path(args.out)
    ground_truth, ground_truth_path = None, None
    if args.source is None:
        from hift.data.synthetic import make_sequence

        frames, ground_truth = make_sequence(SAMPLE_SEED, SAMPLE_FRAMES, SAMPLE_SIZE)
        stream = list(enumerate(frames))
        total, fps, name_of, label = len(frames), 30.0, (lambda i: f"sample frame {i}"), "sample clip"
    else:
        source = FrameSource(args.source)
        if source.kind == "folder":
            with warnings_to_stderr():
                ground_truth, ground_truth_path = _ground_truth_beside(Path(args.source))
        stream, total, fps, name_of, label = source, len(source), source.fps, source.name, short_name(args.source)
    if args.init:
        init_box = parse_box(args.init)
    elif ground_truth is not None:
        init_box = _init_from_ground_truth(ground_truth, ground_truth_path or "the sample clip")
    else:
        raise InputError("--init X,Y,W,H is required for a source without ground truth")
    if ground_truth is not None and total and len(ground_truth) != total:
        print(f"hift demo: warning: {len(ground_truth)} ground-truth boxes for {total} frames; not scoring",
              file=sys.stderr)
        ground_truth = None

    tracker = build_hift_tracker(args.weights, args.device, args.backend, args.param)
    ensure_folder(out)
    progress = tqdm(total=total or None, unit="frame", desc="hift demo", dynamic_ncols=True, file=sys.stderr,
                    disable=args.quiet)
    try:
        with AnnotatedVideoWriter(out / "tracked.mp4", fps) as writer:
            def on_frame(index, frame, box):
                progress.update(1)
                seen = tracker.last_score_map()
                writer.write(frame, box, None if ground_truth is None else ground_truth[index],
                             score=None if seen is None else seen.score)

            result = run_tracker(tracker, stream, init_box, frame_name=name_of, on_frame=on_frame)
    finally:
        progress.close()  # before any error line, which would otherwise share the bar's line
    if result.boxes:  # kept also when a bad frame stopped the run
        write_text_atomic(out / "boxes.txt", format_boxes(result.boxes))
    if result.error is not None:
        kept = f"; the {result.frames} frames before it are in {out / 'boxes.txt'}" if result.boxes else ""
        raise type(result.error)(f"{result.error}{kept}")
    if writer.codec_note:
        print(f"hift demo: note: {writer.codec_note}", file=sys.stderr)
    lines = [f"hift demo: {label}: {result.frames} frames at {result.fps:.1f} FPS (tracker only)",
             f"  video: {out / 'tracked.mp4'}", f"  boxes: {out / 'boxes.txt'}"]
    if ground_truth is not None:
        from hift.evaluation.plots import plot_report

        scores = score_sequence(np.array(result.boxes), ground_truth, "hift")
        report = Report(label, "hift", {"hift": TrackerScores("hift", scores, result.fps, n_sequences=1)}, 1)
        plots = plot_report(report, out)
        lines.insert(1, f"  success AUC {scores.success_auc:.3f}, precision@20px {scores.precision_20:.3f} "
                        f"(convention hift)")
        lines.append(f"  plots: {', '.join(str(p) for p in plots if p.suffix == '.png')}")
    print("\n".join(lines))
    return 0
