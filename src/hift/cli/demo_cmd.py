"""``hift demo``: the default model on a sample clip (generated, with known ground truth) or yours."""

from __future__ import annotations

import sys
from pathlib import Path

from hift.cli.common import short_name
from hift.errors import InputError

SAMPLE_SEED = 20211011  # ICCV 2021; any fixed seed gives the same clip on every machine
SAMPLE_FRAMES = 90
SAMPLE_SIZE = (240, 320)


def add_parser(subparsers):
    from hift.cli.common import add_backend_argument, add_tracker_param_argument
    from hift.io.display import SHOW_HELP
    from hift.io.overlay import OVERLAY_HELP, OVERLAYS

    parser = subparsers.add_parser(
        "demo", help="run the shipped model offline on a sample clip or your video",
        description="Track with the default model. Without --source, a sample clip with known ground truth is "
                    "generated; writes an annotated MP4, the boxes and (with ground truth) success/precision plots.")
    parser.add_argument("--source", help="video file or folder of frames (default: a generated sample clip)")
    parser.add_argument("--init", metavar="X,Y,W,H", help="initial box (required with --source unless the folder "
                        "has a groundtruth.txt / groundtruth_rect.txt beside its frames)")
    parser.add_argument("--out", default="hift_demo", metavar="DIR", help="output folder (default: ./hift_demo)")
    parser.add_argument("--save-video", metavar="FILE",
                        help="the annotated video (default: DIR/tracked.mp4, DIR of --out)")
    parser.add_argument("--overlay", choices=OVERLAYS, default="box", help=OVERLAY_HELP)
    parser.add_argument("--show", action="store_true", help=SHOW_HELP)
    parser.add_argument("--weights", help="checkpoint instead of the shipped model")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda")
    parser.add_argument("--threads", type=int, help="CPU threads")
    add_backend_argument(parser)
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


def _check_video_outputs(args, out: Path) -> Path:
    """The video's path (``--save-video`` or OUT/tracked.mp4), checked writable before the model loads;
    with ``--show``, an InputError now where no window can open."""
    from hift.io.video import check_video_path

    path = Path(args.save_video) if args.save_video else out / "tracked.mp4"
    check_video_path(path)
    if args.show:
        from hift.io.display import require_live_view

        require_live_view("--show")
    return path


def _open_window(args, label: str, stream, init_box):
    """With ``--show``: (the live window, showing the first frame with "starting" at once, the
    model loading after; the frames, the first included); else (None, the frames)."""
    if not args.show:
        return None, stream
    import itertools

    from hift.io.display import LiveWindow

    window = LiveWindow(f"hift demo: {label}", backend=args.backend)
    frames = iter(stream)  # a video is read once: the first frame goes back in front
    first = next(frames, None)
    if first is None:
        return window, frames
    if not isinstance(first[1], Exception):
        window.show_starting(first[1], init_box)
    return window, itertools.chain([first], frames)


def _until_closed(stream, window):
    """The frames of ``stream`` until the live window (where there is one) is closed."""
    for item in stream:
        if window is not None and window.closed_by_user:
            return
        yield item


def _open_clip(args):
    """(frames as (index, frame) pairs, frame count, fps, frame naming, label, ground truth or
    None, its file or None): the sample clip without ``--source``, else the source."""
    from hift.evaluation.results import warnings_to_stderr
    from hift.io.frames import FrameSource

    if args.source is None:
        from hift.data.synthetic import make_sequence

        frames, ground_truth = make_sequence(SAMPLE_SEED, SAMPLE_FRAMES, SAMPLE_SIZE)
        return list(enumerate(frames)), len(frames), 30.0, (lambda i: f"sample frame {i}"), "sample clip", ground_truth, None
    source = FrameSource(args.source)
    ground_truth, ground_truth_path = None, None
    if source.kind == "folder":
        with warnings_to_stderr():
            ground_truth, ground_truth_path = _ground_truth_beside(Path(args.source))
    return source, len(source), source.fps, source.name, short_name(args.source), ground_truth, ground_truth_path


def _initial_box(args, ground_truth, ground_truth_path):
    """``--init``, else the first ground-truth box; without either, one line."""
    from hift.tracking.boxes import parse_box

    if args.init:
        return parse_box(args.init)
    if ground_truth is not None:
        return _init_from_ground_truth(ground_truth, ground_truth_path or "the sample clip")
    raise InputError("--init X,Y,W,H is required for a source without ground truth")


def _track_into_video(tracker, clip, init_box, video_path: Path, args, window):
    """Run ``tracker`` over ``clip`` (:func:`_open_clip`) until the live window (if any) closes,
    writing the video with the overlay of ``--overlay`` (and the ground truth) drawn; returns (the
    run's result, the writer's codec note)."""
    from tqdm import tqdm

    from hift.io.overlay import write_overlaid
    from hift.io.video import AnnotatedVideoWriter
    from hift.tracking.run import run_tracker

    stream, total, fps, name_of, _label, ground_truth, _path = clip
    progress = tqdm(total=total or None, unit="frame", desc="hift demo", dynamic_ncols=True, file=sys.stderr,
                    disable=args.quiet)
    try:
        with AnnotatedVideoWriter(video_path, fps) as writer:
            def on_frame(index, frame, box):
                progress.update(1)
                write_overlaid(writer, args.overlay, tracker, frame, box,
                               None if ground_truth is None else ground_truth[index])
                if window is not None:
                    window.show_tracked(tracker, frame, box, index + 1, args.overlay)

            result = run_tracker(tracker, _until_closed(stream, window), init_box, frame_name=name_of,
                                 on_frame=on_frame)
    finally:
        progress.close()  # before any error line, which would otherwise share the bar's line
        if window is not None:
            window.close()
    return result, writer.codec_note


def _add_scores(lines, result, ground_truth, label: str, out: Path) -> None:
    """The success AUC and precision lines, and the plots written to ``out``."""
    import numpy as np

    from hift.evaluation.conventions import score_sequence
    from hift.evaluation.plots import plot_report
    from hift.evaluation.report import Report, TrackerScores

    scores = score_sequence(np.array(result.boxes), ground_truth, "hift")
    report = Report(label, "hift", {"hift": TrackerScores("hift", scores, result.fps, n_sequences=1)}, 1)
    plots = plot_report(report, out)
    lines.insert(1, f"  success AUC {scores.success_auc:.3f}, precision@20px {scores.precision_20:.3f} "
                    f"(convention hift)")
    lines.append(f"  plots: {', '.join(str(p) for p in plots if p.suffix == '.png')}")


def run(args) -> int:
    from hift.cli.common import set_threads
    from hift.factory import build_tracker
    from hift.io.atomic import ensure_folder, write_text_atomic
    from hift.tracking.run import format_boxes

    from hift.io.guard import guard_command

    guard_command("demo", args)
    set_threads(args.threads)
    out = Path(args.out)
    clip = _open_clip(args)
    total, label, ground_truth, ground_truth_path = clip[1], clip[4], clip[5], clip[6]
    init_box = _initial_box(args, ground_truth, ground_truth_path)
    if ground_truth is not None and total and len(ground_truth) != total:
        print(f"hift demo: warning: {len(ground_truth)} ground-truth boxes for {total} frames; not scoring",
              file=sys.stderr)
        ground_truth = None
        clip = clip[:5] + (None, None)

    ensure_folder(out)
    video_path = _check_video_outputs(args, out)
    window, stream = _open_window(args, label, clip[0], init_box)
    tracker = build_tracker(args.weights, backend=args.backend, device=args.device, params=args.param)
    result, codec_note = _track_into_video(tracker, (stream,) + clip[1:], init_box, video_path, args, window)
    stopped = window is not None and window.closed_by_user
    if stopped and ground_truth is not None:  # scored over the frames tracked before the window closed
        ground_truth = ground_truth[:len(result.boxes)]
    if result.boxes:  # kept also when a bad frame stopped the run
        write_text_atomic(out / "boxes.txt", format_boxes(result.boxes))
    if result.error is not None:
        kept = f"; the {result.frames} frames before it are in {out / 'boxes.txt'}" if result.boxes else ""
        raise type(result.error)(f"{result.error}{kept}")
    if codec_note:
        print(f"hift demo: note: {codec_note}", file=sys.stderr)
    lines = [f"hift demo: {label}: {result.frames} frames at {result.fps:.1f} FPS (tracker only)"
             + (", stopped in the window" if stopped else ""),
             f"  video: {video_path}", f"  boxes: {out / 'boxes.txt'}"]
    if ground_truth is not None:
        _add_scores(lines, result, ground_truth, label, out)
    print("\n".join(lines))
    return 0
