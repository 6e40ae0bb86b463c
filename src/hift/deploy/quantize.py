"""int8 post-training static quantization of the search graph with onnxruntime.quantization.

Opt-in only (``--backend int8``): it changes the arithmetic, so it never reproduces the reference
vectors; its accuracy is measured on DTB70 instead (see the issue notes).

- What is quantized: every convolution with constant weights and every matrix product with a
  constant operand of ``search.onnx`` (backbone, down-sampling, transformer projections and FFN,
  head towers), except a backbone built of depth-wise convolutions (EfficientNet-Lite0, MobileNetV3),
  which stays float32 (:func:`keeps_backbone_float`). The depth-wise correlations (whose "weights"
  are the template features, an input) and everything else (LayerNorm, softmax, GroupNorm) stay
  float32. The template graph stays float32: it runs once per target.
  Measured on the EfficientNet-Lite0 model (``hift_lite0.pt``), int8 against fp32 on 48 crops of the held-out
  selection sequences (training data; ``scripts/int8_fidelity.py``; the score peak is the cell
  with the highest foreground probability): everything quantized, the peak stays in 40% of the
  crops (mean largest change of a cell's probability 0.42); the backbone float32 and the rest
  int8, 90% (0.03). With percentile calibration, the backbone alone quantized kept 46% and the
  backbone with its depth-wise convolutions float32 62%: the other backbone layers matter too.
- Format: QDQ, weights int8 per output channel, activations uint8 (asymmetric). Where the CPU has
  no int8 dot-product instructions (VNNI, AMX), weights use a reduced 7-bit range: there
  onnxruntime's u8s8 kernels use VPMADDUBSW, whose 16-bit intermediate sums can saturate with
  full-range weights; with them the full range is used (on the same crops, 90% against 85%;
  everything quantized, 40% against 33%).
- Calibration: MinMax over real crops, made like the tracker makes them: for each sequence in
  ``<data root>/train/sequences`` (``--calibration-data``, else ``$HIFT_CALIBRATION_DATA``) a template from its first frame's ground truth, and search
  crops of later frames around the ground truth, with the ground-truth size (so the crops look like
  the ones tracking produces). Deterministic (frames taken at a fixed stride).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Iterator, List, Optional, Tuple, Union

import numpy as np

from hift.errors import HiftError, InputError

DEFAULT_CALIBRATION_FRAMES = 48
# bumped when what is quantized, or how, changes (cached int8 graphs are made again)
QUANTIZATION_VERSION = 2
# ISA flags of int8 dot-product instructions, with which full-range int8 weights are safe
INT8_DOT_PRODUCT_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni")


#: where the int8 calibration frames are when no folder is given (a data root holding train/sequences)
CALIBRATION_ENV = "HIFT_CALIBRATION_DATA"


def calibration_data_root(root: Optional[Union[str, Path]] = None) -> Path:
    """``root``, else ``$HIFT_CALIBRATION_DATA``; an InputError saying how to give one when neither is set."""
    import os

    root = root or os.environ.get(CALIBRATION_ENV)
    if not root:
        raise InputError("int8 calibration needs real frames: pass --calibration-data DIR (or set "
                         f"${CALIBRATION_ENV}) holding train/sequences/<name>/img + groundtruth.txt")
    return Path(root)


def calibration_crops(root: Optional[Union[str, Path]] = None, frames: int = DEFAULT_CALIBRATION_FRAMES,
                      exemplar_size: int = 127, instance_size: int = 287
                      ) -> List[Tuple[np.ndarray, np.ndarray]]:
    """(template patch, search patch) uint8 pairs from real sequences, ``frames`` in all."""
    import cv2

    from hift.io.ground_truth import read_boxes
    from hift.tracking.crop import context_size, crop_patch

    root = calibration_data_root(root)
    sequence_root = root / "train" / "sequences"
    if not sequence_root.is_dir():
        raise InputError(f"{sequence_root}: calibration frames not found (int8 needs real frames; "
                         "pass --calibration-data DIR holding train/sequences/<name>/img + groundtruth.txt)")
    sequences = sorted(p for p in sequence_root.iterdir() if (p / "groundtruth.txt").is_file() and (p / "img").is_dir())
    if not sequences:
        raise InputError(f"{sequence_root}: no sequences (<name>/img + groundtruth.txt)")
    per_sequence = max(1, -(-frames // len(sequences)))
    pairs = []
    for folder in sequences:
        images = sorted((folder / "img").iterdir())
        boxes = read_boxes(folder / "groundtruth.txt", warn_nan=False)
        count = min(len(images), len(boxes))
        if count < 2:
            continue
        first = cv2.imread(str(images[0]), cv2.IMREAD_COLOR)
        x, y, w, h = boxes[0]
        center = (x + (w - 1) / 2, y + (h - 1) / 2)
        mean = np.mean(first, axis=(0, 1))
        template = crop_patch(first, center, exemplar_size, round(context_size(w, h)), mean)
        stride = max(1, (count - 1) // per_sequence)
        for index in range(1, count, stride)[:per_sequence]:
            frame = cv2.imread(str(images[index]), cv2.IMREAD_COLOR)
            x, y, w, h = boxes[index]
            if not np.all(np.isfinite(boxes[index])) or w <= 0 or h <= 0 or frame is None:
                continue
            side = context_size(w, h)
            search = crop_patch(frame, (x + (w - 1) / 2, y + (h - 1) / 2), instance_size,
                                round(side * instance_size / exemplar_size), mean)
            pairs.append((template, search))
    return pairs[:frames]


def calibration_pairs(root: Optional[Union[str, Path]] = None, frames: Optional[int] = None
                      ) -> List[Tuple[np.ndarray, np.ndarray]]:
    """:func:`calibration_crops` (``frames`` or the default count); an InputError when none could be
    made. Cheap next to an export: a command checks its calibration data with it before any work."""
    pairs = calibration_crops(root, frames or DEFAULT_CALIBRATION_FRAMES)
    if not pairs:
        raise InputError("no calibration crops could be made from the calibration data")
    return pairs


def _patch_input(patch: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(patch.transpose(2, 0, 1)[None], dtype=np.float32)


class _CalibrationReader:
    """onnxruntime CalibrationDataReader: search crops + template features from the fp32 graph."""

    def __init__(self, template_path: Path, pairs, progress: bool = False):
        import onnxruntime as ort
        from tqdm import tqdm

        session = ort.InferenceSession(str(template_path), providers=["CPUExecutionProvider"])
        names = [o.name for o in session.get_outputs()]
        input_name = session.get_inputs()[0].name
        self.samples: List[Dict[str, np.ndarray]] = []
        cache = {}
        for template, search in pairs:
            key = id(template)
            if key not in cache:
                cache[key] = dict(zip(names, session.run(names, {input_name: _patch_input(template)})))
            self.samples.append({"search": _patch_input(search), **cache[key]})
        self._iterator: Iterator = iter(self.samples)
        self.bar = tqdm(total=len(self.samples), desc="int8 calibration", unit="crop", disable=not progress,
                        leave=False, dynamic_ncols=True)

    def get_next(self):
        sample = next(self._iterator, None)
        if sample is not None:
            self.bar.update(1)
        return sample

    def rewind(self):
        self._iterator = iter(self.samples)


def keeps_backbone_float(model) -> bool:
    """True when the backbone has depth-wise convolutions (inverted-residual blocks), whose int8
    static quantization moves the score peak (see the module docstring)."""
    from torch import nn

    return any(isinstance(m, nn.Conv2d) and m.groups > 1 and m.groups == m.in_channels
               for m in model.backbone.modules())


def has_int8_dot_product() -> bool:
    """The CPU has VNNI or AMX int8 instructions (False where its flags are unknown)."""
    from hift.deploy.fuse import cpu_flags

    return bool(set(INT8_DOT_PRODUCT_FLAGS) & cpu_flags())


def quantization_tag(model) -> str:
    """What the int8 graph of ``model`` depends on besides its weights (names cached graphs)."""
    return f"q{QUANTIZATION_VERSION}{'f' if keeps_backbone_float(model) else ''}{'' if has_int8_dot_product() else 'r'}"


def _backbone_nodes(graph) -> List[str]:
    """Conv/MatMul/Gemm nodes of the exported backbone in an ONNX ``graph`` (the exporter names
    nodes by module path)."""
    return [n.name for n in graph.node if n.op_type in ("Conv", "MatMul", "Gemm") and n.name.startswith("/backbone/")]


def _nodes_with_dynamic_weights(graph) -> List[str]:
    """Conv nodes of an ONNX ``graph`` whose weight is not a constant: the depth-wise correlations
    with the template."""
    constants = {i.name for i in graph.initializer}
    constants |= {o for n in graph.node if n.op_type == "Constant" for o in n.output}
    return [n.name for n in graph.node if n.op_type == "Conv" and len(n.input) > 1 and n.input[1] not in constants]


def excluded_nodes(model, graph_path: Union[str, Path]) -> List[str]:
    """The nodes of the search graph at ``graph_path`` that stay float32 (module docstring)."""
    import onnx

    graph = onnx.load(str(graph_path)).graph
    return _nodes_with_dynamic_weights(graph) + (_backbone_nodes(graph) if keeps_backbone_float(model) else [])


def quantize_search_graph(model, search_path: Union[str, Path], out_path: Union[str, Path],
                          template_path: Union[str, Path], frames: Optional[int] = None,
                          data_root: Optional[Union[str, Path]] = None, progress: bool = False,
                          pairs: Optional[List[Tuple[np.ndarray, np.ndarray]]] = None) -> Path:
    """Write the int8 search graph to ``out_path`` (calibrated on real frames) and return its path;
    ``pairs``: the calibration crops (:func:`calibration_pairs`), read from ``data_root`` when not
    given; ``progress``: a bar over the calibration crops."""
    try:
        from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
        from onnxruntime.quantization.shape_inference import quant_pre_process
    except ImportError:
        raise InputError("int8 needs the 'onnx' extra: pip install 'hift-tracker[onnx]'") from None
    from hift.io.atomic import atomic_path

    search_path, out_path, template_path = Path(search_path), Path(out_path), Path(template_path)
    if pairs is None:
        pairs = calibration_pairs(data_root, frames)
    prepared = out_path.with_name(out_path.stem + "_prepared.onnx")
    try:
        quant_pre_process(str(search_path), str(prepared), skip_symbolic_shape=True)
        source = prepared
    except Exception:  # pre-processing only improves the graph; quantize the original without it
        source = search_path
    excluded = excluded_nodes(model, source)
    reader = _CalibrationReader(template_path, pairs, progress)
    try:
        with atomic_path(out_path) as tmp:
            quantize_static(
                str(source), str(tmp), reader,
                quant_format=QuantFormat.QDQ,
                op_types_to_quantize=["Conv", "MatMul", "Gemm"],
                per_channel=True,
                reduce_range=not has_int8_dot_product(),
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                calibrate_method=CalibrationMethod.MinMax,
                nodes_to_exclude=excluded,
                extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
            )
    except (RuntimeError, ValueError) as error:
        raise HiftError(f"{search_path}: int8 quantization failed ({str(error).strip().splitlines()[0][:160]})") from None
    finally:
        reader.bar.close()
        if prepared.exists():
            prepared.unlink()
    return out_path
