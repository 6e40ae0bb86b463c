"""``hift track``: track one object through a video, a folder of frames, a camera or a stream."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

from hift.errors import InputError

RECORD_SUFFIX = ".run.json"  # OUT/<name>.run.json: what made the boxes OUT/<name>.txt
SOURCE_HELP = ("video file, folder of frames (sorted by name; a folder holding img/ is read from img/), one "
               "image, a camera index (0, 1, ...) or a stream URL (rtsp://..., http://..., https://...)")


def add_parser(subparsers):
    from hift.cli.common import add_backend_argument, add_tracker_param_argument
    from hift.cli.vocabulary import folder_or_old_file
    from hift.io.display import SHOW_HELP
    from hift.io.overlay import OVERLAY_HELP, OVERLAYS

    parser = subparsers.add_parser(
        "track", help="track an object in a video, frame folder, camera or stream",
        description="Track one object. Prints one x,y,w,h line per frame (pysot format, the first being the "
                    "init box) to standard output, or writes them to --boxes FILE or into the folder --out DIR. Ctrl-C (or kill) stops the run: "
                    "the boxes of the frames done are kept, exit 130 (143 for SIGTERM).")
    parser.add_argument("source", help=SOURCE_HELP)
    parser.add_argument("--init", metavar="X,Y,W,H", help="initial box on the first frame (0-based pixels); "
                        "without it, select the box with the mouse (needs a display and the gui extra, pygame)")
    parser.add_argument("--weights", help="checkpoint (released HiFT file or one hift wrote); default: the shipped model")
    parser.add_argument("--boxes", metavar="FILE", help="box file: one x,y,w,h line per frame, the first being the "
                        "init box; '-': standard output, where they go without --boxes and --out")
    parser.add_argument("--out", metavar="DIR", action=folder_or_old_file("old_boxes", "--boxes"),
                        help="output folder: NAME.txt (the boxes, unless --boxes names their file) and "
                             f"NAME{RECORD_SUFFIX} (the run record: source, init box, weights, --param, backend, "
                             "frames, FPS, how the run ended), NAME being the source's (clip for clip.mp4, Gull2 for "
                             "Gull2/img, camera0); the video goes where --save-video says. An existing folder, or "
                             "one written DIR/; any other path is read as --boxes FILE, for one release")
    parser.set_defaults(old_boxes=None)
    parser.add_argument("--save-video", metavar="FILE", help="write the frames with the box drawn (e.g. out.mp4; "
                        "H.264 where the OpenCV build has an encoder, else mp4v, said when written)")
    parser.add_argument("--overlay", choices=OVERLAYS, default="box", help=OVERLAY_HELP)
    parser.add_argument("--show", action="store_true", help=SHOW_HELP)
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    parser.add_argument("--threads", type=int, help="CPU threads for PyTorch and OpenCV")
    add_backend_argument(parser)
    add_tracker_param_argument(parser)
    parser.add_argument("--skip-bad-frames", action="store_true",
                        help="repeat the last box for frames that do not decode (counted) instead of stopping")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _select_box(first_frame):
    from hift.io.display import select_box

    return select_box(first_frame)


def resolve_outputs(args) -> None:
    """Where the boxes and the run record go: ``args.box_file`` (None or ``-``: standard output),
    ``args.record`` (None without ``--out``) and ``args.out_files``, the files made inside
    ``--out`` (labelled for the output guard). ``--out FILE``, the old spelling, is ``--boxes FILE``."""
    from hift.cli.common import output_stem

    if args.old_boxes is not None:
        if args.boxes is not None:
            raise InputError(f"--boxes {args.boxes} and --out {args.old_boxes} (a file, the old spelling of --boxes) "
                             "both name the box file; give --boxes only")
        args.boxes = args.old_boxes
    args.box_file, args.record, args.out_files = args.boxes, None, []
    if args.out:
        stem = output_stem(args.source)
        args.record = str(Path(args.out) / f"{stem}{RECORD_SUFFIX}")
        args.out_files = [("--out", args.record)]
        if args.boxes is None:
            args.box_file = str(Path(args.out) / f"{stem}.txt")
            args.out_files.append(("--out", args.box_file))


def _check_outputs(args) -> None:
    """Fail before the model loads if an output cannot be written."""
    from hift.io.atomic import check_writable, is_stdout
    from hift.io.video import check_video_path

    for label, path in [("--boxes", args.box_file), ("--out", args.record)]:
        if path and not is_stdout(path):
            check_writable(path, label)
    if args.save_video:
        check_video_path(args.save_video)
    if args.show:
        from hift.io.display import require_live_view

        require_live_view("--show")


@contextlib.contextmanager
def new_folders_removed_on_error(*outputs):
    """Folders on the way to the ``outputs`` (file paths; None skipped) that do not exist yet, and
    so are made by the output checks, are removed again (where still empty) if the block raises: a
    refused run leaves nothing behind."""
    new = set()
    for output in outputs:
        if output is None:
            continue
        folder = Path(output).parent
        while folder != folder.parent and not os.path.lexists(folder):
            new.add(folder)
            folder = folder.parent
    try:
        yield
    except BaseException:
        for folder in sorted(new, key=lambda path: len(path.parts), reverse=True):
            with contextlib.suppress(OSError):
                folder.rmdir()  # only an empty one
        raise


def fit_first_box(box, frame_shape, what: str, command: str):
    """``box`` checked against the first frame (one lying wholly outside it is an InputError now,
    before the model loads) and fitted to it (:func:`hift.io.guard.fit_init_box`), with a
    ``hift COMMAND: warning:`` line when that changed it."""
    from hift.io.guard import fit_init_box
    from hift.tracking.boxes import check_init_box

    check_init_box(box, frame_shape, what)
    fitted, note = fit_init_box(box, frame_shape, what)
    if note:
        print(f"hift {command}: warning: {note}", file=sys.stderr)
    return tuple(float(v) for v in fitted)


def _fit_init_box(args, init_box, first_frame):
    """``init_box`` checked against the first frame and clipped to it (:func:`fit_first_box`)."""
    return fit_first_box(init_box, first_frame.shape, "--init" if args.init else "the selected box", "track")


def _open_window(args, first_frame, init_box):
    """With ``--show``, the live window, showing the first frame with "starting" at once while the
    model loads; else None."""
    if not args.show:
        return None
    from hift.io.display import LiveWindow

    window = LiveWindow(f"hift track: {args.source}", backend=args.backend)
    window.show_starting(first_frame, init_box)
    return window


def _first_frame(source, frames):
    """The first (index, frame) of ``frames``; no frame, or one that does not decode, is an InputError."""
    first = next(frames, None)
    if first is None:
        raise InputError(f"{source}: no frames")
    if isinstance(first[1], Exception):
        raise InputError(str(first[1]))
    return first


class _Outputs:
    """Where each tracked frame goes: standard output or the box file, the video, the window, the
    bar. ``done`` keeps the boxes of the frames handled, whatever ends the run."""

    def __init__(self, args, tracker, source, window=None):
        import sys

        from tqdm import tqdm

        from hift.io.atomic import is_standard_output
        from hift.io.video import AnnotatedVideoWriter

        self.args, self.tracker = args, tracker
        self.to_stdout = not args.box_file or is_standard_output(args.box_file)
        self.writer = AnnotatedVideoWriter(args.save_video, source.fps) if args.save_video else None
        self.window = window
        self.progress = tqdm(total=len(source) or None, unit="frame", desc="hift track", dynamic_ncols=True,
                             file=sys.stderr, disable=args.quiet)
        self.done = []  # boxes of the frames handled
        self.drawn = []  # whether each frame in ``done`` went into the video (a skipped bad frame does not)
        self.reader_gone = False  # standard output was closed by its reader
        self.init_box = None  # the box the tracker started from
        self.video_kept = False  # the video was closed holding the frames of the boxes kept
        self.video_error = ""  # why the video could not be written, where it could not

    @property
    def where(self) -> str:
        return "standard output" if self.to_stdout else self.args.box_file

    def on_frame(self, index, frame, box) -> None:
        from hift.io.overlay import write_overlaid

        if self.writer is not None and frame is not None:
            write_overlaid(self.writer, self.args.overlay, self.tracker, frame, box)
        self.done.append(tuple(box))
        self.drawn.append(frame is not None)
        if self.to_stdout and not self.reader_gone:
            self._print_box(box)
        self.progress.update(1)
        if self.window is not None and frame is not None:
            self.window.show_tracked(self.tracker, frame, box, index + 1, self.args.overlay)

    def _print_box(self, box) -> None:
        from hift.tracking.run import format_boxes

        self.progress.clear()
        try:
            sys.stdout.write(format_boxes([box]))
            sys.stdout.flush()
        except BrokenPipeError:  # `hift track ... | head`: the reader has what it wanted
            self.reader_gone = True
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())

    def wants_more(self, stop) -> bool:
        return not (stop.requested or self.reader_gone or (self.window is not None and self.window.closed_by_user))

    def keep(self, ended: str, result=None) -> None:
        """Write the boxes done to their file (standard output has them already) and, with
        ``--out``, the run record saying how the run ``ended``."""
        import json

        from hift.io.atomic import write_text_atomic
        from hift.tracking.run import format_boxes

        if self.done and not self.to_stdout:
            write_text_atomic(self.args.box_file, format_boxes(self.done))
        if self.args.record:
            write_text_atomic(self.args.record, json.dumps(run_record(self, ended, result), indent=2) + "\n")

    def close(self) -> None:
        self.progress.close()
        if self.window is not None:
            self.window.close()

    def finish_video(self) -> str:
        """Close the video when it holds exactly the frames of the boxes kept, else drop it; the note
        for the summary. A video that cannot be written sets ``video_error``."""
        from hift.errors import HiftError

        writer = self.writer
        if writer is None:
            return ""
        if writer.frames == sum(self.drawn) and writer.frames:
            try:
                writer.close()
            except HiftError as error:  # a full disk: the boxes are kept all the same
                self.video_error = str(error)
                return f"; {error}"
            self.video_kept = True
            if writer.codec_note:
                print(f"hift track: note: {writer.codec_note}", file=sys.stderr)
            return f"; video of those frames in {self.args.save_video}"
        writer.discard()  # stopped between drawing a frame and keeping its box
        return "; no video written (it would not match the boxes)" if writer.frames else ""


def run_record(outputs: _Outputs, ended: str, result=None) -> dict:
    """What made the boxes of a run and how it ended (``OUT/<name>.run.json``): the source, the
    init box (0-based x, y, w, h), where the boxes and video went, the tracker as ``hift test``
    records it (weights by content, ``--param``, backend) and the backend that ran; the FPS
    counts the tracker only."""
    from hift import __version__
    from hift.evaluation.run_record import make_record

    args = outputs.args
    tracker = {**make_record("hift", args.weights, args.param, args.backend),
               "runs_as": getattr(outputs.tracker.backend, "name", "")}
    return {"source": str(args.source), "init_box": [float(v) for v in outputs.init_box or ()],
            "boxes": outputs.where, "video": args.save_video if outputs.video_kept else None,
            "frames": len(outputs.done), "ended": ended,
            "fps": None if result is None else round(result.fps, 3),
            "skipped_frames": 0 if result is None else len(result.skipped),
            "tracker": tracker, "hift": __version__}


def _ending(outputs: _Outputs, stopped, result) -> str:
    """How a run ended, in the run record's words."""
    import signal

    if stopped:
        return f"interrupted by {signal.Signals(stopped).name}"
    if result is not None and result.error is not None:
        return f"error: {result.error}"
    if outputs.video_error:
        return f"error: {outputs.video_error}"
    if outputs.reader_gone:
        return "standard output closed by its reader"
    if outputs.window is not None and outputs.window.closed_by_user:
        return "stopped in the window"
    return "finished"


def _track(args, tracker, source, first, frames, outputs, init_box):
    """(run result or None, the signal that stopped the run or None)."""
    from hift.io.signals import Interrupted, StopRequest
    from hift.tracking.run import run_tracker

    stop = StopRequest()

    def all_frames():
        yield first
        for item in frames:
            if not outputs.wants_more(stop):
                return
            yield item

    with stop:
        try:
            result = run_tracker(tracker, all_frames(), init_box, skip_bad_frames=args.skip_bad_frames,
                                 frame_name=source.name, on_frame=outputs.on_frame)
        except Interrupted as error:  # a second signal: stop inside the frame
            return None, error.signum
        except BaseException as error:  # a failure of the tracker itself: keep the boxes, drop the video
            if outputs.writer is not None:
                outputs.writer.discard()
            outputs.keep(f"failed: {type(error).__name__}: {error}")
            raise
        finally:
            outputs.close()
            source.close()
        return result, stop.signum


def _report_interrupted(outputs, stopped: int, video_note: str) -> int:
    import signal

    done = len(outputs.done)
    print(f"hift track: interrupted by {signal.Signals(stopped).name} after {done} frames (the first frame and "
          f"{max(done - 1, 0)} tracked): their {done} boxes are in {outputs.where}{video_note}", file=sys.stderr)
    return 130 if stopped == signal.SIGINT else 143


def _report(args, source, result, outputs, video_note: str) -> int:
    from hift.errors import HiftError

    summary = (f"hift track: {result.frames} frames, {result.tracker_seconds:.2f} s, {result.fps:.1f} FPS "
               f"(tracker only; {result.frames / max(result.wall_seconds, 1e-9):.1f} FPS with decoding and writing)"
               + (f", start-up {result.startup_seconds:.2f} s apart" if result.startup_seconds else ""))
    if result.skipped:
        summary += f", {len(result.skipped)} bad frames skipped (first: {source.name(result.skipped[0])})"
    if source.warning:
        print(f"hift track: warning: {source.warning}", file=sys.stderr)
    if outputs.video_error and result.error is None:
        record = f"; run record in {args.record}" if args.record else ""
        raise HiftError(f"{outputs.video_error}; the {len(outputs.done)} boxes are in {outputs.where}{record}")
    if outputs.reader_gone:
        return 0
    if outputs.window is not None and outputs.window.closed_by_user:
        summary += ", stopped in the window"
    print(summary + ("" if outputs.to_stdout else f"; boxes in {args.box_file}") + video_note
          + (f"; run record in {args.record}" if args.record else ""),
          file=sys.stderr if outputs.to_stdout else sys.stdout)
    if result.error is not None:
        kept = f"; results of the {result.frames} frames before it are in {outputs.where}{video_note}" if outputs.done else ""
        raise HiftError(f"{result.error}{kept}")
    return 0


def run(args) -> int:
    from hift.cli.common import set_threads
    from hift.factory import build_tracker
    from hift.io.frames import FrameSource
    from hift.tracking.boxes import parse_box

    from hift.io.guard import guard_command

    resolve_outputs(args)
    with new_folders_removed_on_error(args.box_file, args.record, args.save_video):  # made by the output checks
        guard_command("track", args)
        set_threads(args.threads)
        init_box = parse_box(args.init) if args.init else None
        _check_outputs(args)
        source = FrameSource(args.source)
        frames = iter(source)
        first = _first_frame(args.source, frames)
        if init_box is None:
            init_box = _select_box(first[1])
        init_box = _fit_init_box(args, init_box, first[1])
        window = _open_window(args, first[1], init_box)
        tracker = build_tracker(args.weights, backend=args.backend, device=args.device, params=args.param)
    outputs = _Outputs(args, tracker, source, window)
    outputs.init_box = init_box
    result, stopped = _track(args, tracker, source, first, frames, outputs, init_box)
    video_note = ""
    try:
        video_note = outputs.finish_video()
    finally:  # the boxes and the record are kept whatever happens to the video
        outputs.keep(_ending(outputs, stopped, result), result)
    if stopped:
        return _report_interrupted(outputs, stopped, video_note)
    return _report(args, source, result, outputs, video_note)
