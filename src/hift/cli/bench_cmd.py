"""``hift bench``: end-to-end speed, per-stage latency, GFLOP and GFLOP/s against a GEMM peak."""

from __future__ import annotations


from pathlib import Path

from hift.errors import InputError
from hift.factory import BACKEND_NAMES as BACKENDS


def _backbones():
    import typing

    from hift.models.config import ModelConfig

    return typing.get_args(typing.get_type_hints(ModelConfig)["backbone"])


def add_parser(subparsers):
    from hift.cli.vocabulary import CommaList

    from argparse import SUPPRESS

    from hift.cli.common import add_tracker_param_argument
    from hift.cli.peer_options import PEER_NAMES, TRACKERS, add_peer_arguments, tracker_lines
    from hift.cli.vocabulary import deprecated

    parser = subparsers.add_parser(
        "bench", help="measure tracker speed (per stage, end to end) on a fixed generated sequence",
        description="Time the tracker on a fixed generated sequence: per-stage latency (crop, backbone, "
                    "correlation + transformer + heads, online filter, template update, post-processing), "
                    "end-to-end FPS (medians with min-max), GFLOP per frame and the nominal GFLOP/s against "
                    "an fp32 GEMM peak measured in the same run, and the machine.")
    parser.add_argument("--weights", help="checkpoint; default: the shipped model, else random weights "
                        "of the published architecture (said in the output)")
    parser.add_argument("--backbone", choices=_backbones(),
                        help="without --weights: the shipped model when it has this backbone, else random "
                             "weights of the published architecture on it (said in the output)")
    parser.add_argument("--backend", default="auto", choices=BACKENDS, metavar="BACKEND",
                        help=f"{', '.join(BACKENDS)} (default: auto, the fastest of fused, onnxruntime and openvino "
                             "measured here, cached)")
    parser.add_argument("--compare", action=CommaList, choices=BACKENDS, metavar="A,B",
                        help="also time these backends in the same run (interleaved) and give the ratios of the "
                             "medians, e.g. --compare eager, or --compare fused,onnxruntime,openvino")
    parser.add_argument("--published", action="store_true",
                        help="time the published tracker (no online filter, no template update) instead of the "
                             "model's own tracker parameters, which is what hift track runs")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda, or auto (cuda when present); "
                                                         "cuda for the eager and fused backends")
    parser.add_argument("--threads", type=int, help="CPU threads for PyTorch, OpenCV and onnxruntime")
    parser.add_argument("--frames", type=int, default=100, help="updates per timed run (default 100)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed runs; the median, minimum and maximum are reported (default 3)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    parser.add_argument("--tracker", dest="trackers", action=CommaList, choices=tuple(TRACKERS), metavar="A,B",
                        help="the trackers timed in this run, interleaved on the same sequence, e.g. --tracker "
                             "hift,nano,csrt (hift, with its stages, is always timed; the others beside it): "
                             + tracker_lines(PEER_NAMES))
    parser.add_argument("--peer", dest="trackers", choices=PEER_NAMES, action=deprecated("--tracker", CommaList),
                        help=SUPPRESS)
    add_tracker_param_argument(parser)
    add_peer_arguments(parser)
    return parser


def _peers(args):
    """[(label, maker), ...] of the peers among ``--tracker`` (hift, timed anyway, left out), in
    their order; a missing model file fails now, before any timing."""
    from functools import partial

    from hift.cli.common import unique_names
    from hift.cli.peer_options import TRACKERS, peer_files
    from hift.factory import build_peer

    files = peer_files(args)
    peers = []
    for name in unique_names(args.trackers, "--tracker"):
        if name == "hift":
            continue
        build_peer(name, files, args.threads)
        label = f"{name}: {TRACKERS[name]}" + (f", {files.nano3_backend}" if name == "nano3" else "")
        peers.append((label, partial(build_peer, name, files, args.threads)))
    return peers


def run(args) -> int:
    from hift.cli.common import set_threads
    from hift.deploy.bench import format_report, run_bench, write_json
    from hift.factory import build_tracker, parse_params

    from hift.io.guard import guard_command
    guard_command("bench", args)
    if args.frames < 2:
        raise InputError(f"--frames must be at least 2, got {args.frames}")
    if args.repeats < 1:
        raise InputError(f"--repeats must be at least 1, got {args.repeats}")
    if args.weights and args.backbone:
        raise InputError(f"--backbone {args.backbone}: the checkpoint --weights names has its own backbone; give one")
    if args.weights and Path(args.weights).is_dir():
        raise InputError(f"--weights {args.weights}: is a folder (an export?); hift bench times a checkpoint "
                         "(.pt), exporting it for each --backend it is given")
    if args.compare and args.backend in args.compare:
        raise InputError(f"--compare {args.backend}: that is the --backend timed already; name others")
    set_threads(args.threads)
    from hift.tracking.params import TrackerParams

    TrackerParams().with_overrides(parse_params(args.param), "--param")  # a bad name or value fails now
    result = run_bench(build_tracker, weights=args.weights, backend=args.backend, device=args.device,
                       frames=args.frames, repeats=args.repeats, backbone=args.backbone, peer=_peers(args),
                       threads=args.threads, compare=args.compare, published=args.published,
                       progress=not args.quiet, param=parse_params(args.param))
    print(format_report(result))
    if args.json:
        write_json(args.json, result)
    return 0
