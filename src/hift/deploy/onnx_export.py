"""ONNX export of HiFT as two graphs.

- ``template.onnx``: the template branch, ``template`` (1, 3, 127, 127) float32 BGR 0..255 ->
  ``template_high``, ``template_middle``, ``template_low`` (the three backbone levels). It runs
  once per target.
- ``search.onnx``: the search branch and the head, ``search`` (1, 3, 287, 287) plus the three
  template features as inputs -> ``cls1`` (1, 2, 11, 11), ``cls2`` (1, 1, 11, 11), ``loc`` (1, 4, 11, 11),
  and the search crop's own backbone levels ``search_high``, ``search_middle``, ``search_low``
  (what the tracker's online filter learns on; a runtime without it may ignore them). It runs
  once per frame.

The graphs are traced from the eval-mode PyTorch model (the published layout quirk of the
modulation layer included), with constant folding; onnxruntime folds BatchNorm into the
convolutions when it loads them. Needs the ``onnx`` extra (onnx, onnxruntime).
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path
from typing import Dict, Optional, Union

import torch
from torch import nn

from hift.errors import HiftError, InputError

OPSET = 17
FEATURE_NAMES = ("template_high", "template_middle", "template_low")
OUTPUT_NAMES = ("cls1", "cls2", "loc")
SEARCH_FEATURE_NAMES = ("search_high", "search_middle", "search_low")
# Bumped when the graphs' inputs or outputs change, so that cached exports are redone.
LAYOUT_VERSION = 2


class TemplateBranch(nn.Module):
    """template (1, 3, 127, 127) -> the three backbone levels."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, template: torch.Tensor):
        high, middle, low = self.model.extract(template)
        return high, middle, low


class SearchBranch(nn.Module):
    """search (1, 3, 287, 287) + template levels -> cls1, cls2, loc and the search levels."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, search, template_high, template_middle, template_low):
        search_features = self.model.extract(search)
        outputs = self.model.head_forward(search_features, [template_high, template_middle, template_low])
        return (outputs["cls1"], outputs["cls2"], outputs["loc"], *search_features)


def _export(module: nn.Module, inputs, path: Path, input_names, output_names) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about python ints from shapes (sizes are fixed)
        torch.onnx.export(module, inputs, str(path), input_names=list(input_names), output_names=list(output_names),
                          opset_version=OPSET, do_constant_folding=True, dynamo=False)


MANIFEST = "hift_onnx.json"
#: the manifest's ``format``: ONNX graphs only, or with their OpenVINO IR (``hift export --format openvino``)
ONNX_FORMAT, IR_FORMAT = "hift-onnx", "hift-openvino-ir"
INT8_FILE = "search_int8.onnx"
IR_FILES = ("template.xml", "template.bin", "search.xml", "search.bin")
#: every file ``hift export --format onnx|openvino [--int8]`` writes into its folder
EXPORT_FILES = (MANIFEST, "template.onnx", "search.onnx", INT8_FILE, *IR_FILES)
# what an interrupted writer of those files may leave beside them: an atomic write's temporary
# file, the IR's staging folder, the int8 graph's pre-processed copy
_EXPORT_LEFTOVERS = re.compile(r"^(?:\.(?:hift_onnx|template|search|search_int8)\..+\.tmp(?:\.\w+)?"
                               r"|\.(?:template|search)-ir-\w+|search_int8_prepared\.onnx)$")


def read_manifest(directory: Union[str, Path]) -> dict:
    """The manifest of a folder ``hift export --format onnx|openvino`` wrote; InputError (one
    line naming the file) when it cannot be read or is not a JSON object."""
    path = Path(directory) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"{path}: cannot read the export manifest ({error})") from None
    if not isinstance(manifest, dict):
        raise InputError(f"{path}: not an export manifest (expected a JSON object)")
    return manifest


def check_export_folder(out_dir: Union[str, Path]) -> None:
    """InputError (one line) unless ``out_dir`` may take a new export whole: it does not exist, is an
    empty folder, or is a folder an earlier export wrote (it holds the manifest and only the files
    an export writes). Any other folder may hold a user's files, which replacing it would lose."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return  # absent (a file is refused by the command's output guard)
    try:
        names = sorted(entry.name for entry in out_dir.iterdir())
    except OSError as error:
        raise InputError(f"{out_dir}: cannot read the output folder ({error.strerror or error})") from None
    if not names:
        return
    if MANIFEST not in names:
        raise InputError(f"{out_dir}: holds files but no {MANIFEST}, so it is not a folder hift export wrote; "
                         "refusing to replace it (give a new or empty folder)")
    foreign = [name for name in names if name not in EXPORT_FILES and not _EXPORT_LEFTOVERS.match(name)]
    if foreign:
        raise InputError(f"{out_dir}: an exported model folder that also holds {foreign[0]!r}, which hift export "
                         "does not write; refusing to replace it (move that out, or give another folder)")


def _fresh_output_folder(out_dir: Path) -> Path:
    """``out_dir``, made if missing, without an earlier export's int8 graph and OpenVINO IR."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"{out_dir}: cannot create the output folder ({error.strerror})") from None
    for name in (INT8_FILE, *IR_FILES):
        try:
            (out_dir / name).unlink(missing_ok=True)
        except OSError as error:
            raise InputError(f"{out_dir / name}: cannot remove an earlier export's file ({error.strerror})") from None
    return out_dir


def export_onnx(model: nn.Module, out_dir: Union[str, Path], exemplar_size: int = 127,
                instance_size: int = 287, tracker_params: Optional[dict] = None) -> Dict[str, Path]:
    """Write ``template.onnx`` and ``search.onnx`` (and the manifest ``hift_onnx.json`` describing
    them, with the model's ``tracker_params`` when given) into ``out_dir``; returns
    {"template": path, "search": path}. An earlier export's int8 graph and OpenVINO IR there are
    removed (they would be run with the new graphs); each file is written atomically, the folder
    as a whole is not (``hift export`` builds it in :func:`hift.io.atomic.atomic_folder`)."""
    try:
        import onnx
    except ImportError:
        raise InputError("ONNX export needs the 'onnx' extra: pip install 'hift-tracker[onnx]'") from None
    from hift.io.atomic import atomic_path, write_text_atomic

    out_dir = _fresh_output_folder(Path(out_dir))
    # The wrappers are put in eval mode too: the exporter restores the wrapper's mode afterwards,
    # recursively, which would leave a fresh (training-mode) wrapper's model in training mode.
    was_training = model.training
    model = model.eval()
    device = next(model.parameters()).device
    template = torch.zeros(1, 3, exemplar_size, exemplar_size, device=device)
    search = torch.zeros(1, 3, instance_size, instance_size, device=device)
    with torch.no_grad():
        features = tuple(model.extract(template))
    paths = {"template": out_dir / "template.onnx", "search": out_dir / "search.onnx"}
    try:
        with atomic_path(paths["template"]) as tmp:
            _export(TemplateBranch(model).eval(), (template,), tmp, ["template"], FEATURE_NAMES)
            onnx.checker.check_model(str(tmp))
        with atomic_path(paths["search"]) as tmp:
            _export(SearchBranch(model).eval(), (search, *features), tmp, ["search", *FEATURE_NAMES],
                    OUTPUT_NAMES + SEARCH_FEATURE_NAMES)
            onnx.checker.check_model(str(tmp))
    except (RuntimeError, onnx.checker.ValidationError) as error:
        raise HiftError(f"{out_dir}: ONNX export failed ({str(error).strip().splitlines()[0][:160]})") from None
    finally:
        model.train(was_training)
    description = {
        "format": ONNX_FORMAT,
        "opset": OPSET,
        "layout_version": LAYOUT_VERSION,
        "template": {"file": "template.onnx", "input": {"template": [1, 3, exemplar_size, exemplar_size]},
                     "outputs": {name: list(f.shape) for name, f in zip(FEATURE_NAMES, features)}},
        "search": {"file": "search.onnx",
                   "inputs": {"search": [1, 3, instance_size, instance_size],
                              **{name: list(f.shape) for name, f in zip(FEATURE_NAMES, features)}},
                   "outputs": list(OUTPUT_NAMES + SEARCH_FEATURE_NAMES)},
        "pixels": "BGR float32 0..255, no normalisation",
        "model_config": _config_dict(model),
        # crop pixel of search feature cell 0 (cell u at 8 u + origin); null: maps centred on the crop
        "search_feature_origin": model.search_feature_origin,
        "feature_stride": model.feature_stride,
        "tracker_params": tracker_params,
    }
    write_text_atomic(out_dir / MANIFEST, json.dumps(description, indent=2) + "\n")
    return paths


def record_openvino_ir(out_dir: Union[str, Path], files: Dict[str, Dict[str, str]], openvino_version: str) -> dict:
    """Name the OpenVINO IR of each graph (``files``: {"template"|"search": {"xml": name, "bin":
    name}}) in ``out_dir``'s manifest and mark its format ``hift-openvino-ir``; the ONNX entries stay,
    so onnxruntime still runs the folder. Returns the manifest written."""
    from hift.io.atomic import write_text_atomic

    path = Path(out_dir) / MANIFEST
    description = json.loads(path.read_text())
    description["format"] = IR_FORMAT
    description["openvino_version"] = openvino_version
    for branch, names in files.items():
        description[branch]["ir"] = dict(names)
    write_text_atomic(path, json.dumps(description, indent=2) + "\n")
    return description


def _config_dict(model) -> dict:
    from hift.config import to_dict

    config = getattr(model, "config", None)
    return to_dict(config) if config is not None else {}
