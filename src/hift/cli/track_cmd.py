"""``hift track``: track one object through a video, a folder of frames, a camera or a stream."""

from __future__ import annotations

import os
import sys

from hift.errors import InputError

SOURCE_HELP = ("video file, folder of frames (sorted by name; a folder holding img/ is read from img/), one "
               "image, a camera index (0, 1, ...) or a stream URL (rtsp://..., http://..., https://...)")


def add_parser(subparsers):
    from hift.cli.common import add_tracker_param_argument
    from hift.io.overlay import OVERLAYS

    parser = subparsers.add_parser(
        "track", help="track an object in a video, frame folder, camera or stream",
        description="Track one object. Prints one x,y,w,h line per frame (pysot format, the first being the "
                    "init box) to standard output, or writes them to --out. Ctrl-C (or kill) stops the run: "
                    "the boxes of the frames done are kept, exit 130 (143 for SIGTERM).")
    parser.add_argument("source", help=SOURCE_HELP)
    parser.add_argument("--init", metavar="X,Y,W,H", help="initial box on the first frame (0-based pixels); "
                        "without it, select the box with the mouse (needs a display and an OpenCV build with a "
                        "GUI: the gui extra)")
    parser.add_argument("--weights", help="checkpoint (released HiFT file or one hift wrote); default: the shipped model")
    parser.add_argument("--out", help="result file: one x,y,w,h line per frame, the first being the init box; "
                        "'-' or none: standard output")
    parser.add_argument("--save-video", metavar="FILE", help="write the frames with the box drawn (e.g. out.mp4; "
                        "H.264 where the OpenCV build has an encoder, else mp4v, said when written)")
    parser.add_argument("--overlay", choices=OVERLAYS, default="box",
                        help="what --save-video draws beside the frame number and score: none, box (default) or "
                             "score (the box and HiFT's classification score map over the search region)")
    parser.add_argument("--show", action="store_true", help="show the frames with the box in a window while "
                        "tracking (needs a display and an OpenCV build with a GUI: the gui extra); q or Esc stops")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    parser.add_argument("--threads", type=int, help="CPU threads for PyTorch and OpenCV")
    parser.add_argument("--backend", default="fused", help="fused (default; the exact fast path), eager (plain "
                        "PyTorch), onnxruntime or int8")
    add_tracker_param_argument(parser)
    parser.add_argument("--skip-bad-frames", action="store_true",
                        help="repeat the last box for frames that do not decode (counted) instead of stopping")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _select_box(first_frame):
    from hift.io.display import require_gui

    require_gui("selecting the first box with the mouse (no --init given)", "pass --init X,Y,W,H")
    from hift.io.display import BoxSelection

    return BoxSelection(first_frame).run()


def _check_outputs(args) -> None:
    """Fail before the model loads if an output cannot be written."""
    from hift.io.atomic import check_writable, is_stdout
    from hift.io.video import check_video_path

    if args.out and not is_stdout(args.out):
        check_writable(args.out, "--out")
    if args.save_video:
        check_video_path(args.save_video)
    if args.show:
        from hift.io.display import require_gui

        require_gui("--show")


def run(args) -> int:
    from tqdm import tqdm

    from hift.cli.common import build_hift_tracker, set_threads
    from hift.errors import HiftError
    from hift.io.atomic import is_standard_output, write_text_atomic
    from hift.io.frames import FrameSource
    from hift.io.signals import Interrupted, StopRequest
    from hift.io.overlay import write_overlaid
    from hift.io.video import AnnotatedVideoWriter
    from hift.tracking.boxes import parse_box
    from hift.tracking.run import format_boxes, run_tracker

    from hift.io.guard import guard_command
    guard_command("track", args)
    set_threads(args.threads)
    init_box = parse_box(args.init) if args.init else None
    _check_outputs(args)
    boxes_to_stdout = not args.out or is_standard_output(args.out)
    source = FrameSource(args.source)
    frames = iter(source)
    first = next(frames, None)
    if first is None:
        raise InputError(f"{args.source}: no frames")
    if isinstance(first[1], Exception):
        raise InputError(str(first[1]))
    if init_box is None:
        init_box = _select_box(first[1])
    from hift.io.guard import fit_init_box
    init_box, note = fit_init_box(init_box, first[1].shape, "--init" if args.init else "the selected box")
    if note:
        print(f"hift track: warning: {note}", file=sys.stderr)
    tracker = build_hift_tracker(args.weights, args.device, args.backend, args.param)

    writer = AnnotatedVideoWriter(args.save_video, source.fps) if args.save_video else None
    window = None
    if args.show:
        from hift.io.display import LiveWindow

        window = LiveWindow(f"hift track: {args.source}")
    progress = tqdm(total=len(source) or None, unit="frame", desc="hift track", dynamic_ncols=True,
                    file=sys.stderr, disable=args.quiet)
    done = []  # boxes of the frames handled, kept whatever ends the run
    drawn = []  # whether each frame in ``done`` went into the video (a skipped bad frame does not)
    reader_gone = []  # standard output was closed by its reader

    def on_frame(index, frame, box):
        if writer is not None and frame is not None:
            write_overlaid(writer, args.overlay, tracker, frame, box)
        done.append(tuple(box))
        drawn.append(frame is not None)
        if boxes_to_stdout and not reader_gone:
            progress.clear()
            try:
                sys.stdout.write(format_boxes([box]))
                sys.stdout.flush()
            except BrokenPipeError:  # `hift track ... | head`: the reader has what it wanted
                reader_gone.append(True)
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        progress.update(1)
        if window is not None and frame is not None:
            window.show(frame, box)

    def all_frames():
        yield first
        for item in frames:
            if stop.requested or reader_gone or (window is not None and window.closed_by_user):
                return
            yield item

    interrupted, result = None, None
    stop = StopRequest()
    with stop:
        try:
            result = run_tracker(tracker, all_frames(), init_box, skip_bad_frames=args.skip_bad_frames,
                                 frame_name=source.name, on_frame=on_frame)
        except Interrupted as error:  # a second signal: stop inside the frame
            interrupted = error.signum
        except BaseException:  # a failure of the tracker itself: keep the boxes, drop the video
            if writer is not None:
                writer.discard()
            if done and not boxes_to_stdout:
                write_text_atomic(args.out, format_boxes(done))
            raise
        finally:
            progress.close()
            source.close()
            if window is not None:
                window.close()
        stopped = interrupted or stop.signum
    video_note = ""
    if writer is not None:
        if writer.frames == sum(drawn) and writer.frames:
            writer.close()
            video_note = f"; video of those frames in {args.save_video}"
            if writer.codec_note:
                print(f"hift track: note: {writer.codec_note}", file=sys.stderr)
        else:  # stopped between drawing a frame and keeping its box
            writer.discard()
            video_note = "; no video written (it would not match the boxes)" if writer.frames else ""
    where = "standard output" if boxes_to_stdout else args.out
    if done and not boxes_to_stdout:
        write_text_atomic(args.out, format_boxes(done))
    summary_stream = sys.stderr if boxes_to_stdout else sys.stdout
    if stopped:
        import signal

        name = signal.Signals(stopped).name
        print(f"hift track: interrupted by {name} after {len(done)} frames (the first frame and {max(len(done) - 1, 0)} "
              f"tracked): their {len(done)} boxes are in {where}{video_note}", file=sys.stderr)
        return 130 if stopped == signal.SIGINT else 143
    summary = (f"hift track: {result.frames} frames, {result.tracker_seconds:.2f} s, {result.fps:.1f} FPS "
               f"(tracker only; {result.frames / max(result.wall_seconds, 1e-9):.1f} FPS with decoding and writing)")
    if result.skipped:
        summary += f", {len(result.skipped)} bad frames skipped (first: {source.name(result.skipped[0])})"
    if source.warning:
        print(f"hift track: warning: {source.warning}", file=sys.stderr)
    if reader_gone:
        return 0
    if window is not None and window.closed_by_user:
        summary += ", stopped in the window"
    print(summary + ("" if boxes_to_stdout else f"; boxes in {args.out}") + video_note, file=summary_stream)
    if result.error is not None:
        kept = f"; results of the {result.frames} frames before it are in {where}{video_note}" if done else ""
        raise HiftError(f"{result.error}{kept}")
    return 0
