"""``hift bench``: end-to-end speed, per-stage latency, GFLOP and GFLOP/s against a GEMM peak."""

from __future__ import annotations

from pathlib import Path

from hift.errors import InputError

BACKENDS = ("eager", "fused", "onnxruntime", "int8")


def _default_nano_dir() -> Path:
    # <repo>/../shared/peers/nanotrack_v2 for a source checkout (src/hift/cli/bench_cmd.py)
    return Path(__file__).resolve().parents[3].parent / "shared" / "peers" / "nanotrack_v2"


def add_parser(subparsers):
    parser = subparsers.add_parser(
        "bench", help="measure tracker speed (per stage, end to end) on a fixed generated sequence",
        description="Time the tracker on a fixed generated sequence: per-stage latency (crop, backbone, "
                    "correlation + transformer + heads, post-processing), end-to-end FPS, GFLOP per frame "
                    "and achieved GFLOP/s against an fp32 GEMM peak measured in the same run.")
    parser.add_argument("--weights", help="checkpoint; default: the shipped model, else random weights "
                        "of the published architecture (said in the output)")
    parser.add_argument("--backbone", choices=("alexnet", "efficientnet_lite0"),
                        help="time random weights of this architecture instead of the shipped model "
                             "(without --weights; random AlexNet HiFT when no model is shipped)")
    parser.add_argument("--backend", default="fused", choices=BACKENDS, help="default: fused")
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda (eager and fused backends)")
    parser.add_argument("--threads", type=int, help="CPU threads for PyTorch, OpenCV and onnxruntime")
    parser.add_argument("--frames", type=int, default=100, help="updates per timed run (default 100)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed runs; the best and the median are reported (default 3)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    parser.add_argument("--peer", choices=("nano",), help="also time a peer tracker on the same sequence: "
                        "nano = NanoTrack v2 through OpenCV's TrackerNano")
    parser.add_argument("--nano-dir", default=str(_default_nano_dir()),
                        help="folder with nanotrack_backbone_sim.onnx and nanotrack_head_sim.onnx "
                             "(default <repo>/../shared/peers/nanotrack_v2)")
    parser.add_argument("--nano-backbone", help="NanoTrack backbone ONNX file (default: in --nano-dir)")
    parser.add_argument("--nano-head", help="NanoTrack neck/head ONNX file (default: in --nano-dir)")
    return parser


def run(args) -> int:
    from hift.deploy import prefer_passive_threads

    if args.backend == "fused":
        prefer_passive_threads()  # before torch is imported (NNPACK + OpenMP pools, see there)
    from hift.cli.common import set_threads
    from hift.deploy.bench import format_report, run_bench, write_json

    if args.frames < 2:
        raise InputError(f"--frames must be at least 2, got {args.frames}")
    if args.repeats < 1:
        raise InputError(f"--repeats must be at least 1, got {args.repeats}")
    set_threads(args.threads)
    nano = None
    if args.peer == "nano":
        folder = Path(args.nano_dir)
        nano = (Path(args.nano_backbone) if args.nano_backbone else folder / "nanotrack_backbone_sim.onnx",
                Path(args.nano_head) if args.nano_head else folder / "nanotrack_head_sim.onnx")
        for path in nano:
            if not path.is_file():
                raise InputError(f"{path}: NanoTrack model file not found (use --nano-dir or --nano-backbone/--nano-head)")
    result = run_bench(weights=args.weights, backend=args.backend, device=args.device, frames=args.frames,
                       repeats=args.repeats, backbone=args.backbone, nano=nano, threads=args.threads)
    print(format_report(result))
    if args.json:
        write_json(args.json, result)
    return 0
