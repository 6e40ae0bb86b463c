"""``hift export --format onnx OUT_DIR``: the model as two ONNX graphs (template; search + head);
``hift export --format openvino OUT_DIR``: the same graphs and beside them their OpenVINO IR;
``hift export --format checkpoint OUT.pt``: an inference-only checkpoint with tracker parameters."""

from __future__ import annotations

from hift.errors import InputError


def add_parser(subparsers):
    from hift.cli.common import add_tracker_param_argument

    parser = subparsers.add_parser(
        "export", help="export the network for deployment (ONNX, OpenVINO IR, or an inference-only checkpoint)",
        description="Export HiFT as two ONNX graphs: template.onnx (template branch, run once per target) and "
                    "search.onnx (search branch + head, taking the template features as inputs). "
                    "--format openvino also writes their OpenVINO IR (template.xml/.bin, search.xml/.bin), "
                    "which --backend openvino then loads without converting the ONNX graphs. "
                    "--int8 also writes search_int8.onnx, statically quantized on real frames. "
                    "--format checkpoint writes OUT as a checkpoint with only the weights, the model config and "
                    "the tracker parameters (--param), e.g. a training run's best.pt made shippable.")
    parser.add_argument("out_dir", metavar="OUT", help="folder for the graphs (new, empty, or an earlier export, "
                                                       "which is replaced whole), or the checkpoint file")
    parser.add_argument("--format", default="onnx", choices=("onnx", "openvino", "checkpoint"),
                        help="export format (onnx; openvino: the ONNX graphs and their OpenVINO IR)")
    parser.add_argument("--weights", help="checkpoint; default: the shipped model")
    parser.add_argument("--half", action="store_true", help="checkpoint: store float16 weights (BatchNorm statistics and "
                        "values beyond float16's range stay float32)")
    add_tracker_param_argument(parser)
    parser.add_argument("--int8", action="store_true", help="also write the int8 search graph (search_int8.onnx)")
    parser.add_argument("--calibration-data", metavar="DIR",
                        help="data root with train/sequences for int8 calibration (default: $HIFT_CALIBRATION_DATA)")
    parser.add_argument("--calibration-frames", type=int, default=48, help="calibration crops (default 48)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def run(args) -> int:
    from pathlib import Path

    from hift.deploy.onnx_export import INT8_FILE, MANIFEST, check_export_folder, export_onnx
    from hift.io.atomic import atomic_folder
    from hift.factory import resolve_weights
    from hift.io.checkpoint import load_model
    from hift.io.guard import guard_command

    guard_command("export", args)
    if args.format == "checkpoint":
        return _export_checkpoint(args)
    if args.param or args.half:
        raise InputError(f"--{'param' if args.param else 'half'} is for --format checkpoint")
    if args.calibration_frames < 1:
        raise InputError(f"--calibration-frames must be at least 1, got {args.calibration_frames}")
    _require_extras(args.format, args.int8)  # before the model loads
    out = Path(args.out_dir)
    check_export_folder(out)  # a folder of a user's files is refused before any work
    calibration = None
    if args.int8:  # bad calibration data is found before the model loads or anything is written
        from hift.deploy.quantize import calibration_pairs

        calibration = calibration_pairs(args.calibration_data, args.calibration_frames)
    from tqdm import tqdm

    from hift.io.checkpoint import read_checkpoint
    from hift.tracking.tracker import tracker_params_from_checkpoint

    steps = tqdm(total=2 + args.int8, desc="hift export", unit="step", disable=args.quiet, dynamic_ncols=True)
    try:
        # built whole beside OUT, then put in its place: a failure or ^C leaves the earlier export as it was
        with atomic_folder(out) as staging:
            steps.set_postfix_str("loading the model")
            source = resolve_weights(args.weights)
            model = load_model(source)
            params = tracker_params_from_checkpoint(read_checkpoint(source), source)
            steps.update(1)
            steps.set_postfix_str("ONNX graphs" + (" and OpenVINO IR" if args.format == "openvino" else ""))
            paths = export_onnx(model, staging, tracker_params=params.to_dict())
            written = [paths["template"], paths["search"]]
            if args.format == "openvino":
                from hift.deploy.openvino import export_openvino_ir

                ir = export_openvino_ir(model, staging, onnx_paths=paths)
                written += [path for xml in ir.values() for path in (xml, xml.with_suffix(".bin"))]
            steps.update(1)
            if args.int8:
                from hift.deploy.quantize import quantize_search_graph

                steps.set_postfix_str("int8 calibration")
                written.append(quantize_search_graph(model, paths["search"], staging / INT8_FILE,
                                                     template_path=paths["template"], progress=not args.quiet,
                                                     pairs=calibration))
                steps.update(1)
            written.append(staging / MANIFEST)
    finally:
        steps.close()  # before any error line, which would otherwise share the bar's line
    print(f"hift export: wrote {', '.join(str(out / path.name) for path in written)}")
    return 0


def _require_extras(export_format: str, int8: bool) -> None:
    """InputError naming the extra where a module the export needs does not import: onnx (the
    ``onnx`` extra; also onnxruntime for ``int8``), and openvino for ``--format openvino``."""
    needed = [("onnx", export_format)] + [("onnxruntime", "onnx")] * int8
    needed += [("openvino", "openvino")] * (export_format == "openvino")
    for module, extra in needed:
        try:
            __import__(module)
        except ImportError:
            raise InputError(f"--format {export_format}{' --int8' if int8 else ''} needs {module}, the {extra} "
                             f"extra: pip install \"hift-tracker[{extra}]\"") from None
        except Exception as error:  # installed but broken (e.g. a shared library that does not load)
            raise InputError(f"--format {export_format}{' --int8' if int8 else ''} needs {module}, which is "
                             f"installed but does not import ({type(error).__name__}: "
                             f"{str(error).splitlines()[0] if str(error) else ''}); `hift doctor` says more") from None


def _export_checkpoint(args) -> int:
    from hift.factory import parse_params, resolve_weights
    from hift.io.checkpoint import read_checkpoint, save_inference_copy
    from hift.tracking.tracker import tracker_params_from_checkpoint

    if args.int8:
        raise InputError("--int8 is for --format onnx")
    _refuse_folder_name(args.out_dir)
    source = resolve_weights(args.weights)
    data = read_checkpoint(source)
    params = tracker_params_from_checkpoint(data, source).with_overrides(parse_params(args.param), "--param")
    path = save_inference_copy(source, args.out_dir, half=args.half, tracker_params=params.to_dict(), data=data)
    print(f"hift export: wrote {path} (tracker parameters: "
          f"{', '.join(f'{k}={v}' for k, v in params.to_dict().items())})")
    return 0


def _refuse_folder_name(out) -> None:
    """InputError where OUT of ``--format checkpoint`` names a folder: an existing one, or a path
    ending in a separator (``somedir/``), which would otherwise become a file of that name."""
    import os

    text = os.fspath(out)
    if text.endswith(tuple(sep for sep in (os.sep, os.altsep) if sep)):
        raise InputError(f"OUT {text}: ends in a path separator, so names a folder; --format checkpoint writes "
                         f"a file: give its name (e.g. {os.path.join(text, 'model.pt')})")
    if os.path.isdir(text):
        raise InputError(f"OUT {text}: is a folder; --format checkpoint writes a file: give its name "
                         f"(e.g. {os.path.join(text, 'model.pt')})")
