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


def _check_video_outputs(args, path: Path) -> None:
    """The video's path checked writable before the model loads; with ``--show``, an InputError
    now where no window can open."""
    from hift.io.video import check_video_path

    check_video_path(path)
    if args.show:
        from hift.io.display import require_live_view

        require_live_view("--show")


def _open_window(args, label: str, first_frame, init_box):
    """With ``--show``, the live window, showing the first frame with "starting" at once while the
    model loads; else None."""
    if not args.show:
        return None
    from hift.io.display import LiveWindow

    window = LiveWindow(f"hift demo: {label}", backend=args.backend)
    window.show_starting(first_frame, init_box)
    return window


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
    """(``--init``, else the first ground-truth box; what to call it in messages); without
    either, one line."""
    from hift.tracking.boxes import parse_box

    if args.init:
        return parse_box(args.init), "--init"
    if ground_truth is not None:
        where = ground_truth_path or "the sample clip"
        return _init_from_ground_truth(ground_truth, where), f"{where}:1"
    raise InputError("--init X,Y,W,H is required for a source without ground truth")


def _fit_initial_box(args, init_box, what: str, first_frame):
    """The initial box checked against the first frame before the model loads; ``--init`` is
    clipped to it as in ``hift track``, a ground-truth box is tracked as given (as ``hift test``
    does)."""
    from hift.cli.track_cmd import fit_first_box
    from hift.tracking.boxes import check_init_box

    if args.init:
        return fit_first_box(init_box, first_frame.shape, what, "demo")
    check_init_box(init_box, first_frame.shape, what)
    return init_box


def _track_into_video(tracker, clip, init_box, writer, done: list, args, window):
    """Run ``tracker`` over ``clip`` (:func:`_open_clip`) until the live window (if any) closes or
    a stop signal comes, writing into ``writer`` with the overlay of ``--overlay`` (and the ground
    truth) drawn and appending each frame's box to ``done``; returns (the run's result, None where
    a second signal cut it short inside a frame; the signal that stopped the run, or None)."""
    from tqdm import tqdm

    from hift.io.overlay import write_overlaid
    from hift.io.signals import Interrupted, StopRequest
    from hift.tracking.run import run_tracker

    stream, total, _fps, name_of, _label, ground_truth, _path = clip
    progress = tqdm(total=total or None, unit="frame", desc="hift demo", dynamic_ncols=True, file=sys.stderr,
                    disable=args.quiet)
    stop = StopRequest()

    def on_frame(index, frame, box):
        progress.update(1)
        write_overlaid(writer, args.overlay, tracker, frame, box, None if ground_truth is None else ground_truth[index])
        done.append(tuple(box))
        if window is not None:
            window.show_tracked(tracker, frame, box, index + 1, args.overlay)

    def frames():
        for count, item in enumerate(_until_closed(stream, window)):
            if count and stop.requested:  # the first frame always: it starts the tracker
                return
            yield item

    with stop:
        try:
            return run_tracker(tracker, frames(), init_box, frame_name=name_of, on_frame=on_frame), stop.signum
        except Interrupted:  # a second signal: stopped inside a frame
            return None, stop.signum
        finally:
            progress.close()  # before any error line, which would otherwise share the bar's line
            if window is not None:
                window.close()


def _close_video(writer, frames: int, video_path: Path) -> tuple:
    """Commit the video when it holds exactly the ``frames`` whose boxes are kept, else drop it:
    (the note for the closing line, the error line where it could not be written or "")."""
    from hift.errors import HiftError

    if writer.frames != frames or not frames:
        writer.discard()  # stopped between drawing a frame and keeping its box
        return ("; no video written (it would not match the boxes)" if writer.frames else ""), ""
    try:
        writer.close()
    except HiftError as error:  # a full disk: the boxes are kept all the same
        return f"; {error}", str(error)
    return f"; video of those frames in {video_path}", ""


def _keep_boxes(path: Path, boxes) -> None:
    from hift.io.atomic import write_text_atomic
    from hift.tracking.run import format_boxes

    if boxes:
        write_text_atomic(path, format_boxes(boxes))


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


def _prepare(args, boxes_file: Path, video_path: Path):
    """Everything before the first frame is tracked, each input and output checked before the
    model loads: (the clip of :func:`_open_clip`, its frames from the first on and its ground
    truth None where it does not match them; the initial box; the live window or None; the tracker)."""
    import itertools

    from hift.cli.track_cmd import _first_frame
    from hift.factory import build_tracker
    from hift.io.atomic import ensure_folder

    clip = _open_clip(args)
    total, label, ground_truth, ground_truth_path = clip[1], clip[4], clip[5], clip[6]
    init_box, what = _initial_box(args, ground_truth, ground_truth_path)
    if ground_truth is not None and total and len(ground_truth) != total:
        print(f"hift demo: warning: {len(ground_truth)} ground-truth boxes for {total} frames; not scoring",
              file=sys.stderr)
        clip = clip[:5] + (None, None)
    frames = iter(clip[0])  # a video is read once: the first frame goes back in front
    first = _first_frame(args.source or "the sample clip", frames)
    init_box = _fit_initial_box(args, init_box, what, first[1])
    ensure_folder(boxes_file.parent)
    _check_video_outputs(args, video_path)
    window = _open_window(args, label, first[1], init_box)
    tracker = build_tracker(args.weights, backend=args.backend, device=args.device, params=args.param)
    return (itertools.chain([first], frames),) + clip[1:], init_box, window, tracker


def _report(result, clip, window, writer, written, out: Path) -> int:
    """The closing lines of a run that went to its end (or to a closed window or a bad frame);
    ``written``: (the box file, the video, the note saying what became of the video)."""
    ground_truth, label = clip[5], clip[4]
    boxes_file, video_path, video_note = written
    if result.error is not None:
        where = f"; the {result.frames} frames before it are in {boxes_file}{video_note}" if result.boxes else ""
        raise type(result.error)(f"{result.error}{where}")
    if writer.codec_note:
        print(f"hift demo: note: {writer.codec_note}", file=sys.stderr)
    closed = window is not None and window.closed_by_user
    if closed and ground_truth is not None:  # scored over the frames tracked before the window closed
        ground_truth = ground_truth[:len(result.boxes)]
    lines = [f"hift demo: {label}: {result.frames} frames at {result.fps:.1f} FPS (tracker only)"
             + (", stopped in the window" if closed else ""),
             f"  video: {video_path}", f"  boxes: {boxes_file}"]
    if ground_truth is not None:
        _add_scores(lines, result, ground_truth, label, out)
    print("\n".join(lines))
    return 0


def run(args) -> int:
    import signal

    from hift.cli.common import set_threads
    from hift.cli.track_cmd import new_folders_removed_on_error
    from hift.errors import HiftError
    from hift.io.signals import EXIT_CODES
    from hift.io.video import AnnotatedVideoWriter

    from hift.io.guard import guard_command

    out = Path(args.out)
    boxes_file = out / "boxes.txt"
    video_path = Path(args.save_video) if args.save_video else out / "tracked.mp4"
    with new_folders_removed_on_error(boxes_file, video_path):  # a refused run leaves no new folder
        guard_command("demo", args)
        set_threads(args.threads)
        clip, init_box, window, tracker = _prepare(args, boxes_file, video_path)
    writer = AnnotatedVideoWriter(video_path, clip[2])
    done = []  # the boxes of the frames handled, whatever ends the run
    try:
        result, stopped = _track_into_video(tracker, clip, init_box, writer, done, args, window)
    except BaseException:  # a failure of the tracker itself: keep the boxes, drop the video
        writer.discard()
        _keep_boxes(boxes_file, done)
        raise
    try:
        video_note, video_error = _close_video(writer, len(done), video_path)
    finally:  # the boxes are kept whatever happens to the video
        _keep_boxes(boxes_file, done)
    if stopped:
        print(f"hift demo: interrupted by {signal.Signals(stopped).name} after {len(done)} frames (the first frame "
              f"and {max(len(done) - 1, 0)} tracked): their {len(done)} boxes are in {boxes_file}{video_note}",
              file=sys.stderr)
        return EXIT_CODES.get(stopped, 128 + stopped)
    if video_error and result.error is None:
        raise HiftError(f"{video_error}; the {len(done)} boxes are in {boxes_file}")
    return _report(result, clip, window, writer, (boxes_file, video_path, video_note), out)
