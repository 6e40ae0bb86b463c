"""How far int8 moves a model's outputs from fp32, per quantization variant, on crops of the
held-out selection sequences (training data, not a benchmark): the share of crops whose
highest-scoring cell (cls1 foreground probability) stays the same, and the mean of the largest
change of a cell's probability. What ``hift/deploy/quantize.py`` cites for keeping a depth-wise
backbone in float32.

    python scripts/int8_fidelity.py [--weights W] [--out DIR]     # from the repository root

Needs ../shared/data/train/sequences and the onnx extra. The calibration reads every training
sequence, these four included (other frames), so their crops are not wholly unseen by the scales.
"""

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from hift.deploy import quantize as q
from hift.deploy.onnx_export import export_onnx
from hift.io.checkpoint import default_weights_path, load_model
from hift.io.ground_truth import read_boxes
from hift.tracking.crop import context_size, crop_patch

HELD_OUT = ("Biker", "S0310", "BMX3", "Gull1")  # splits/nanotrack_v3_selection_sequences.txt


def held_out_crops(root: Path, per_sequence: int = 12):
    """(template, search) pairs: template from frame 0, search crops off-centre (as in tracking)."""
    pairs = []
    for name in HELD_OUT:
        folder = root / name
        images = sorted((folder / "img").iterdir())
        boxes = read_boxes(folder / "groundtruth.txt", warn_nan=False)
        first = cv2.imread(str(images[0]))
        x, y, w, h = boxes[0]
        mean = np.mean(first, axis=(0, 1))
        template = crop_patch(first, (x + (w - 1) / 2, y + (h - 1) / 2), 127, round(context_size(w, h)), mean)
        count = min(len(images), len(boxes))
        for index in list(range(3, count, max(1, count // per_sequence)))[:per_sequence]:
            x, y, w, h = boxes[index]
            if w > 0 and h > 0:
                centre = (x + (w - 1) / 2 + 0.15 * w, y + (h - 1) / 2 - 0.1 * h)
                pairs.append((template, crop_patch(cv2.imread(str(images[index])), centre, 287,
                                                   round(context_size(w, h) * 287 / 127), mean)))
    return pairs


def outputs(template_path: Path, search_path: Path, pairs):
    template = ort.InferenceSession(str(template_path), providers=["CPUExecutionProvider"])
    search = ort.InferenceSession(str(search_path), providers=["CPUExecutionProvider"])
    names = [o.name for o in template.get_outputs()]
    result = []
    for template_patch, search_patch in pairs:
        feeds = dict(zip(names, template.run(names, {template.get_inputs()[0].name: q._patch_input(template_patch)})))
        feeds[search.get_inputs()[0].name] = q._patch_input(search_patch)
        result.append(search.run(["cls1"], feeds)[0])
    return result


def foreground(cls1: np.ndarray) -> np.ndarray:
    return torch.softmax(torch.from_numpy(cls1), 1)[0, 1].numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", help="checkpoint (default: the shipped model)")
    parser.add_argument("--out", help="folder for the graphs (default: a temporary one)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    model = load_model(args.weights or default_weights_path())
    out = Path(args.out or tempfile.mkdtemp(prefix="hift_int8_"))
    paths = export_onnx(model, out)
    prepared = out / "prepared.onnx"
    quant_pre_process(str(paths["search"]), str(prepared), skip_symbolic_shape=True)
    root = q.calibration_data_root() / "train" / "sequences"
    pairs = held_out_crops(root)
    reference = [foreground(c) for c in outputs(paths["template"], paths["search"], pairs)]
    graph = onnx.load(str(prepared)).graph
    dynamic, backbone = q._nodes_with_dynamic_weights(graph), q._backbone_nodes(graph)
    calibration = q.calibration_crops(None, q.DEFAULT_CALIBRATION_FRAMES)
    variants = {"everything quantized, 7-bit weights": (True, []), "everything quantized": (False, []),
                "backbone float32": (False, backbone), "backbone float32, 7-bit weights": (True, backbone)}
    print(f"{len(pairs)} held-out crops of {', '.join(HELD_OUT)}; "
          f"the rule of hift/deploy/quantize.py keeps this backbone float32: {q.keeps_backbone_float(model)}")
    for name, (reduce_range, excluded) in variants.items():
        path = out / f"int8_{len(excluded)}_{int(reduce_range)}.onnx"
        quantize_static(str(prepared), str(path), q._CalibrationReader(paths["template"], calibration),
                        quant_format=QuantFormat.QDQ, op_types_to_quantize=["Conv", "MatMul", "Gemm"],
                        per_channel=True, reduce_range=reduce_range, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
                        nodes_to_exclude=dynamic + excluded,
                        extra_options={"ActivationSymmetric": False, "WeightSymmetric": True})
        got = [foreground(c) for c in outputs(paths["template"], path, pairs)]
        kept = np.mean([np.argmax(a) == np.argmax(b) for a, b in zip(reference, got)])
        change = np.mean([np.abs(a - b).max() for a, b in zip(reference, got)])
        print(f"{name}: score peak kept in {100 * kept:.0f}% of crops, mean largest change {change:.3f}")


if __name__ == "__main__":
    main()
