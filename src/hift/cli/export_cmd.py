"""``hift export --format onnx OUT_DIR``: the model as two ONNX graphs (template; search + head)."""

from __future__ import annotations

from hift.errors import InputError


def add_parser(subparsers):
    parser = subparsers.add_parser(
        "export", help="export the network for deployment (ONNX)",
        description="Export HiFT as two ONNX graphs: template.onnx (template branch, run once per target) and "
                    "search.onnx (search branch + head, taking the template features as inputs). "
                    "--int8 also writes search_int8.onnx, statically quantized on real frames.")
    parser.add_argument("out_dir", metavar="OUT_DIR", help="folder to write the graphs into")
    parser.add_argument("--format", default="onnx", choices=("onnx",), help="export format (onnx)")
    parser.add_argument("--weights", help="checkpoint; default: the shipped model")
    parser.add_argument("--int8", action="store_true", help="also write the int8 search graph (search_int8.onnx)")
    parser.add_argument("--calibration-data", metavar="DIR",
                        help="data root with train/sequences for int8 calibration (default <repo>/../shared/data)")
    parser.add_argument("--calibration-frames", type=int, default=48, help="calibration crops (default 48)")
    return parser


def run(args) -> int:
    from pathlib import Path

    from hift.cli.common import resolve_weights
    from hift.deploy.onnx_export import export_onnx
    from hift.io.checkpoint import load_model

    if args.calibration_frames < 1:
        raise InputError(f"--calibration-frames must be at least 1, got {args.calibration_frames}")
    model = load_model(resolve_weights(args.weights))
    paths = export_onnx(model, args.out_dir)
    written = [paths["template"], paths["search"]]
    if args.int8:
        from hift.deploy.quantize import quantize_search_graph

        written.append(quantize_search_graph(model, paths["search"], Path(args.out_dir) / "search_int8.onnx",
                                             template_path=paths["template"], frames=args.calibration_frames,
                                             data_root=args.calibration_data))
    print(f"hift export: wrote {', '.join(str(p) for p in written)}")
    return 0
