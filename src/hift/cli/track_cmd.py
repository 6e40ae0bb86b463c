"""``hift track``: track one object through a video, a folder of frames or a camera."""

from __future__ import annotations

import os
import sys

from hift.errors import InputError


def add_parser(subparsers):
    from hift.cli.common import add_tracker_param_argument

    parser = subparsers.add_parser("track", help="track an object in a video, frame folder or camera",
                                   description="Track one object. Writes one x,y,w,h line per frame (pysot format).")
    parser.add_argument("source", help="video file, folder of frames (sorted by name) or camera index")
    parser.add_argument("--init", metavar="X,Y,W,H", help="initial box on the first frame (0-based pixels); "
                        "without it, select the box with the mouse (needs a display)")
    parser.add_argument("--weights", help="checkpoint (released HiFT file or one hift wrote); default: the shipped model")
    parser.add_argument("--out", help="result file: one x,y,w,h line per frame, the first being the init box")
    parser.add_argument("--save-video", metavar="FILE", help="write the frames with the box drawn (e.g. out.mp4)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    parser.add_argument("--threads", type=int, help="CPU threads for PyTorch and OpenCV")
    parser.add_argument("--backend", default="fused", help="fused (default; the exact fast path), eager (plain "
                        "PyTorch), onnxruntime or int8")
    add_tracker_param_argument(parser)
    parser.add_argument("--skip-bad-frames", action="store_true",
                        help="repeat the last box for frames that do not decode (counted) instead of stopping")
    return parser


def _select_box(source, first_frame):
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or sys.platform in ("win32", "darwin")):
        raise InputError("no --init box given and no display to select one with the mouse; pass --init X,Y,W,H")
    import cv2

    try:
        box = cv2.selectROI("hift: select the target, then press ENTER", first_frame, showCrosshair=True)
        cv2.destroyAllWindows()
    except cv2.error:
        raise InputError("no --init box given and this OpenCV build has no GUI to select one; pass --init X,Y,W,H") from None
    if box[2] <= 0 or box[3] <= 0:
        raise InputError("no box selected")
    return tuple(float(v) for v in box)


def run(args) -> int:
    from tqdm import tqdm

    from hift.cli.common import build_hift_tracker, set_threads
    from hift.io.atomic import write_text_atomic
    from hift.io.video import AnnotatedVideoWriter
    from hift.io.frames import FrameSource
    from hift.tracking.boxes import parse_box
    from hift.tracking.run import format_boxes, run_tracker
    from hift.errors import HiftError

    set_threads(args.threads)
    init_box = parse_box(args.init) if args.init else None
    source = FrameSource(args.source)
    frames = iter(source)
    first = next(frames, None)
    if first is None:
        raise InputError(f"{args.source}: no frames")
    if isinstance(first[1], Exception):
        raise InputError(str(first[1]))
    if init_box is None:
        init_box = _select_box(args.source, first[1])
    tracker = build_hift_tracker(args.weights, args.device, args.backend, args.param)

    writer = AnnotatedVideoWriter(args.save_video, source.fps) if args.save_video else None
    progress = tqdm(total=len(source) or None, unit="frame", desc="hift track", dynamic_ncols=True, file=sys.stderr)

    def on_frame(index, frame, box):
        progress.update(1)
        if writer is not None:
            writer.write(frame, box)

    def all_frames():
        yield first
        yield from frames

    try:
        result = run_tracker(tracker, all_frames(), init_box, skip_bad_frames=args.skip_bad_frames,
                             frame_name=source.name, on_frame=on_frame)
    finally:
        progress.close()
        source.close()
        if writer is not None:
            writer.close()
    if args.out and result.boxes:
        write_text_atomic(args.out, format_boxes(result.boxes))
    summary = (f"hift track: {result.frames} frames, {result.tracker_seconds:.2f} s, {result.fps:.1f} FPS "
               f"(tracker only; {result.frames / max(result.wall_seconds, 1e-9):.1f} FPS with decoding and writing)")
    if result.skipped:
        summary += f", {len(result.skipped)} bad frames skipped (first: {source.name(result.skipped[0])})"
    print(summary)
    if result.error is not None:
        kept = f"; results of the {result.frames} frames before it are in {args.out}" if args.out and result.boxes else ""
        raise HiftError(f"{result.error}{kept}")
    return 0
