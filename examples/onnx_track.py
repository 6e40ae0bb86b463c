"""Track with the two graphs of ``hift export --format onnx DIR`` using onnxruntime and numpy only.

For deploying HiFT where hift is not installed (a robot, a small board). It runs the published
tracker (fixed template, best cell of the penalised, windowed score, smoothed size); the
shipped model's online filter and template update are hift's additions and are not reproduced.

    python onnx_track.py DIR frames.npy X,Y,W,H        # frames: (N, H, W, 3) uint8 BGR

The only step outside numpy is decoding images or video into that array (OpenCV, imageio, the
camera driver ...). One ``x,y,w,h`` line per frame is printed, the first being the init box.
"""

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort

# The published tracker's parameters (pysot/tracker/hift_tracker.py of the ICCV 2021 release).
EXEMPLAR, INSTANCE = 127, 287          # template and search crop sides, pixels
CONTEXT = 0.5                          # context around the box in the template
PENALTY_K, WINDOW_INFLUENCE, LR = 0.08, 0.42, 0.3
STRIDE, OFFSET = 16, 63                # output cell (i, j) sits at (16 j + 63, 16 i + 63) on the search crop
MIN_SIZE = 10


def context_side(w, h):
    pad = CONTEXT * (w + h)
    return math.sqrt((w + pad) * (h + pad))


def resize_bilinear(image, side):
    """(H, W, 3) uint8 -> (side, side, 3): bilinear with half-pixel centres (as cv2.resize)."""
    height, width = image.shape[:2]

    def axis(n_in):
        x = (np.arange(side) + 0.5) * n_in / side - 0.5
        x = np.clip(x, 0, n_in - 1)
        low = np.floor(x).astype(int)
        high = np.minimum(low + 1, n_in - 1)
        return low, high, (x - low)[:, None]

    y0, y1, fy = axis(height)
    x0, x1, fx = axis(width)
    top = image[y0].astype(np.float32)
    bottom = image[y1].astype(np.float32)
    rows = top + (bottom - top) * fy[:, :, None]
    out = rows[:, x0] + (rows[:, x1] - rows[:, x0]) * fx[None, :, :]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def crop(frame, center, out_side, crop_side, fill):
    """The crop_side square around center (padded with fill outside the frame), resized to out_side."""
    crop_side = int(crop_side)
    half = (crop_side + 1) / 2
    x0, y0 = int(math.floor(center[0] - half + 0.5)), int(math.floor(center[1] - half + 0.5))
    patch = np.empty((crop_side, crop_side, 3), np.uint8)
    patch[:] = fill
    height, width = frame.shape[:2]
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + crop_side, width), min(y0 + crop_side, height)
    if sx1 > sx0 and sy1 > sy0:
        patch[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = frame[sy0:sy1, sx0:sx1]
    return patch if crop_side == out_side else resize_bilinear(patch, out_side)


def network_input(patch):
    """uint8 (H, W, 3) BGR -> float32 (1, 3, H, W), 0..255, no normalisation."""
    return np.ascontiguousarray(patch.transpose(2, 0, 1)[None], dtype=np.float32)


class OnnxHiFT:
    def __init__(self, folder):
        folder = Path(folder)
        manifest = json.loads((folder / "hift_onnx.json").read_text())
        self.template = ort.InferenceSession(str(folder / manifest["template"]["file"]),
                                             providers=["CPUExecutionProvider"])
        self.search = ort.InferenceSession(str(folder / manifest["search"]["file"]),
                                           providers=["CPUExecutionProvider"])
        self.feature_names = [o.name for o in self.template.get_outputs()]
        hanning = np.hanning(11)
        self.window = np.outer(hanning, hanning).reshape(-1)

    def init(self, frame, box):
        x, y, w, h = box
        self.center = np.array([x + (w - 1) / 2, y + (h - 1) / 2])
        self.size = np.array([w, h], dtype=np.float64)
        self.fill = np.mean(frame, axis=(0, 1)).astype(np.uint8)
        self.template_side = round(context_side(w, h))
        patch = crop(frame, self.center, EXEMPLAR, self.template_side, self.fill)
        features = self.template.run(self.feature_names, {"template": network_input(patch)})
        self.features = dict(zip(self.feature_names, features))

    def update(self, frame):
        height, width = frame.shape[:2]
        side = context_side(*self.size)
        if self.size[0] * self.size[1] > 0.5 * height * width:
            side = self.template_side
        scale = EXEMPLAR / side
        patch = crop(frame, self.center, INSTANCE, round(side * INSTANCE / EXEMPLAR), self.fill)
        cls1, cls2, loc = self.search.run(["cls1", "cls2", "loc"], {"search": network_input(patch), **self.features})

        # score: (softmax(cls1)[1] + cls2) / 2 per cell
        logits = cls1[0].reshape(2, -1).astype(np.float64)
        logits -= logits.max(axis=0)
        foreground = np.exp(logits[1]) / np.exp(logits).sum(axis=0)
        score = (foreground + cls2[0].reshape(-1)) / 2

        # boxes: loc = tanh(distance / 143) to the (left, right, top, bottom) edges from each cell
        left, right, top, bottom = np.arctanh(np.clip(loc[0].astype(np.float64), -0.99, 0.99)) * (INSTANCE // 2)
        cells = STRIDE * np.arange(11) + OFFSET - INSTANCE // 2  # cell positions from the crop's centre
        px, py = np.meshgrid(cells, cells)
        bw, bh = (left + right).reshape(-1), (top + bottom).reshape(-1)
        bx = (px - left + (left + right) / 2).reshape(-1)
        by = (py - top + (top + bottom) / 2).reshape(-1)

        # penalty on changes of size and aspect ratio, then the cosine window
        def change(r):
            return np.maximum(r, 1 / (r + 1e-5))

        def with_context(w, h):
            pad = (w + h) * 0.5
            return np.sqrt((w + pad) * (h + pad))

        tw, th = self.size * scale
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            penalty = np.exp(-(change((tw / (th + 1e-5)) / (bw / (bh + 1e-5)))
                               * change(with_context(bw, bh) / with_context(tw, th)) - 1) * PENALTY_K)
            ranked = penalty * score * (1 - WINDOW_INFLUENCE) + self.window * WINDOW_INFLUENCE
        best = int(np.argmax(np.where(np.isnan(ranked), -np.inf, ranked)))

        rate = penalty[best] * score[best] * LR
        cx = min(max(self.center[0] + bx[best] / scale, 0.0), width)
        cy = min(max(self.center[1] + by[best] / scale, 0.0), height)
        w = min(max(self.size[0] * (1 - rate) + bw[best] / scale * rate, MIN_SIZE), width)
        h = min(max(self.size[1] * (1 - rate) + bh[best] / scale * rate, MIN_SIZE), height)
        self.center, self.size = np.array([cx, cy]), np.array([w, h])
        return (cx - w / 2, cy - h / 2, w, h), float(score[best])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", help="folder written by hift export --format onnx")
    parser.add_argument("frames", help=".npy file of (N, H, W, 3) uint8 BGR frames")
    parser.add_argument("init", help="X,Y,W,H of the target on the first frame (0-based pixels)")
    args = parser.parse_args(argv)
    frames = np.load(args.frames, mmap_mode="r")
    box = tuple(float(v) for v in args.init.split(","))
    tracker = OnnxHiFT(args.folder)
    tracker.init(np.asarray(frames[0]), box)
    print(",".join(f"{v:.4f}" for v in box))
    for frame in frames[1:]:
        box, _ = tracker.update(np.asarray(frame))
        print(",".join(f"{v:.4f}" for v in box))
    return 0


if __name__ == "__main__":
    sys.exit(main())
