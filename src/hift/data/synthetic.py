"""Procedural synthetic tracking sequences, deterministic from a seed.

A scene is a textured target moving over a textured background, with similar-looking distractors,
an occluder passing in front of the target, motion/defocus blur episodes, scale and aspect-ratio
change, camera motion (pan, shake and zoom) and illumination change. All parameters are drawn once
from ``numpy.random.default_rng(seed)``; frame t is then a pure function of the parameters and t
(:meth:`SyntheticScene.frame`), so a training sampler can render any single frame without the
ones before it, and ``make_sequence(seed, n)`` always returns the same frames.

Ground truth is the target's full extent (x, y, w, h), 0-based pixels, also while it is partly
occluded; the target always stays inside the frame.

Uses: smoke tests, a fixed validation set (:func:`write_synthetic_set`), demos, and pretraining
(:class:`SyntheticSource`).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Tuple

import cv2
import numpy as np

from hift.data.track import Source, Track

TWO_PI = 2.0 * math.pi


# ----------------------------------------------------------------------------------------------
# textures


def _noise(rng: np.random.Generator, height: int, width: int, cell: float, octaves: int = 4) -> np.ndarray:
    """Multi-octave value noise in [0, 1], shape (height, width), features about ``cell`` px wide."""
    out = np.zeros((height, width), dtype=np.float32)
    amplitude, total = 1.0, 0.0
    for _ in range(octaves):
        gh, gw = max(2, int(height / cell) + 2), max(2, int(width / cell) + 2)
        grid = rng.random((gh, gw), dtype=np.float32)
        out += amplitude * cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        total += amplitude
        amplitude *= 0.5
        cell = max(1.0, cell / 2)
    out /= total
    low, high = float(out.min()), float(out.max())
    return (out - low) / max(high - low, 1e-6)


def _palette(rng: np.random.Generator, saturated: bool) -> np.ndarray:
    """Two BGR colours to blend a texture between."""
    if saturated:
        hsv = np.array([[[rng.integers(0, 180), rng.integers(150, 256), rng.integers(120, 256)],
                         [rng.integers(0, 180), rng.integers(60, 256), rng.integers(20, 200)]]], dtype=np.uint8)
    else:
        base = rng.integers(0, 180)
        hsv = np.array([[[base, rng.integers(10, 90), rng.integers(50, 140)],
                         [(base + rng.integers(0, 40)) % 180, rng.integers(10, 90), rng.integers(110, 230)]]],
                       dtype=np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0].astype(np.float32)


def make_texture(rng: np.random.Generator, height: int, width: int, style: str,
                 colours: Optional[np.ndarray] = None) -> np.ndarray:
    """A (height, width, 3) uint8 texture: ``noise``, ``stripes``, ``checker``, ``blobs`` or ``ground``."""
    saturated = style != "ground"
    colours = _palette(rng, saturated) if colours is None else colours
    if style in ("stripes", "checker"):
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    if style == "stripes":
        angle = rng.uniform(0, math.pi)
        period = rng.uniform(4, max(5.0, min(height, width) / 2))
        t = 0.5 + 0.5 * np.sin(TWO_PI * (xx * math.cos(angle) + yy * math.sin(angle)) / period)
        t = 0.8 * t + 0.2 * _noise(rng, height, width, 4, 2)
    elif style == "checker":
        period = rng.uniform(3, max(4.0, min(height, width) / 3))
        t = ((np.floor(xx / period) + np.floor(yy / period)) % 2).astype(np.float32)
        t = 0.85 * t + 0.15 * _noise(rng, height, width, 3, 2)
    elif style == "blobs":
        t = _noise(rng, height, width, max(3.0, min(height, width) / 3), 3)
        t = (t > 0.5).astype(np.float32) * 0.8 + 0.2 * _noise(rng, height, width, 2, 2)
    elif style == "ground":
        t = _noise(rng, height, width, rng.uniform(40, 120), 5)
    else:
        t = _noise(rng, height, width, max(2.0, min(height, width) / rng.uniform(2, 6)), 4)
    t = t[:, :, None]
    image = colours[0] * (1 - t) + colours[1] * t
    return np.clip(image, 0, 255).astype(np.uint8)


def make_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Aerial-looking ground: large-scale noise with tinted fields, roads and buildings.

    The noise is made at half resolution and upsampled (it is smooth anyway), which keeps a scene
    cheap enough to build per training sample.
    """
    half_h, half_w = max(2, height // 2), max(2, width // 2)
    image = cv2.resize(make_texture(rng, half_h, half_w, "ground"), (width, height), interpolation=cv2.INTER_LINEAR)
    detail = cv2.resize(_noise(rng, half_h, half_w, 12.0, 3), (width, height), interpolation=cv2.INTER_LINEAR)
    area = height * width
    for _ in range(int(rng.integers(6, 14) * area / 2e5) + 3):  # fields: tinted, textured rectangles
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        w, h = int(rng.integers(20, max(21, width // 3))), int(rng.integers(20, max(21, height // 3)))
        x1, y1 = min(width, x + w), min(height, y + h)
        tint = rng.uniform(60, 220, 3).astype(np.float32)
        shade = (0.7 + 0.6 * detail[y:y1, x:x1])[:, :, None]
        image[y:y1, x:x1] = np.clip(0.5 * image[y:y1, x:x1] + 0.5 * tint * shade, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(2, 6))):  # roads
        colour = tuple(int(v) for v in rng.integers(40, 200, 3))
        p0 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        p1 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.line(image, p0, p1, colour, int(rng.integers(3, 14)), cv2.LINE_AA)
    for _ in range(int(rng.integers(10, 30) * area / 2e5) + 5):  # buildings, small clutter
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        w, h = int(rng.integers(4, 30)), int(rng.integers(4, 30))
        cv2.rectangle(image, (x, y), (x + w, y + h), colour, -1 if rng.random() < 0.7 else 2)
    return image


def make_mask(rng: np.random.Generator, size: int, shape: Optional[str] = None) -> np.ndarray:
    """(size, size) float32 alpha in [0, 1] filling the square: rectangle, ellipse or rounded box."""
    shape = shape or str(rng.choice(["rect", "ellipse", "rounded"]))
    mask = np.zeros((size, size), dtype=np.float32)
    if shape == "ellipse":
        cv2.ellipse(mask, (size // 2, size // 2), (size // 2, size // 2), 0, 0, 360, 1.0, -1, cv2.LINE_AA)
    elif shape == "rounded":
        r = size // 5
        cv2.rectangle(mask, (r, 0), (size - 1 - r, size - 1), 1.0, -1)
        cv2.rectangle(mask, (0, r), (size - 1, size - 1 - r), 1.0, -1)
        for cx in (r, size - 1 - r):
            for cy in (r, size - 1 - r):
                cv2.circle(mask, (cx, cy), r, 1.0, -1, cv2.LINE_AA)
    else:
        mask[:] = 1.0
    return mask


# ----------------------------------------------------------------------------------------------
# scene


def _wave(rng: np.random.Generator, count: int, amplitude: float, min_cycles: float, max_cycles: float):
    """Parameters of a sum of ``count`` sinusoids (amplitudes, cycles per sequence, phases)."""
    amps = amplitude * rng.uniform(0.3, 1.0, count) / np.arange(1, count + 1)
    cycles = rng.uniform(min_cycles, max_cycles, count)
    phases = rng.uniform(0, TWO_PI, count)
    return amps, cycles, phases


def _eval_wave(wave, u: float) -> float:
    amps, cycles, phases = wave
    return float(np.sum(amps * np.sin(TWO_PI * cycles * u + phases)))


@dataclass
class _Object:
    texture: np.ndarray
    mask: np.ndarray
    size: float  # geometric-mean side in pixels
    aspect: float  # w / h
    path_x: tuple
    path_y: tuple
    centre: Tuple[float, float]
    scale_wave: tuple
    aspect_wave: tuple
    in_front: bool = False


class SyntheticScene:
    """All random parameters of one sequence; ``box(t)`` and ``frame(t)`` are deterministic."""

    def __init__(self, seed: int, num_frames: int = 100, size: Tuple[int, int] = (240, 320)):
        self.seed = int(seed)
        self.num_frames = int(num_frames)
        self.height, self.width = (int(v) for v in size)
        rng = np.random.default_rng(self.seed)
        H, W = self.height, self.width
        short = min(H, W)
        self.margin = max(H, W) // 2
        self.background = make_background(rng, H + 2 * self.margin, W + 2 * self.margin)

        # camera: slow pan, fast shake, zoom
        self.pan_x = _wave(rng, 2, 0.5 * self.margin, 0.2, 1.0)
        self.pan_y = _wave(rng, 2, 0.5 * self.margin, 0.2, 1.0)
        shake = rng.uniform(0, 0.03 * short)
        self.shake_x = _wave(rng, 2, shake, 4.0, 12.0)
        self.shake_y = _wave(rng, 2, shake, 4.0, 12.0)
        self.zoom = _wave(rng, 1, rng.uniform(0, 0.12), 0.2, 1.0)

        # target
        style = str(rng.choice(["noise", "stripes", "checker", "blobs"]))
        colours = _palette(rng, True)
        self.target = self._make_object(rng, style, colours, short)
        # distractors: similar objects (same style, nearby colours)
        self.distractors: List[_Object] = []
        for _ in range(int(rng.integers(0, 4))):
            near = np.clip(colours + rng.normal(0, 30, colours.shape), 0, 255).astype(np.float32)
            obj = self._make_object(rng, style if rng.random() < 0.7 else "noise", near, short)
            obj.in_front = rng.random() < 0.3
            self.distractors.append(obj)
        # occluder crossing the target once
        self.occluder = None
        if rng.random() < 0.6:
            side = int(rng.integers(24, 64))
            occ_texture = make_texture(rng, side, side, "ground")
            occ_mask = make_mask(rng, side, str(rng.choice(["ellipse", "rounded", "rect"])))
            t_mid = rng.uniform(0.2, 0.8)
            duration = rng.uniform(0.08, 0.25)
            occ_size = self.target.size * rng.uniform(0.6, 1.4)
            angle = rng.uniform(0, TWO_PI)
            self.occluder = (occ_texture, occ_mask, t_mid, duration, occ_size, angle, rng.uniform(0.5, 2.0))
        # blur episodes: (start, end, kind, strength, angle)
        self.blur = []
        for _ in range(int(rng.integers(0, 3))):
            start = rng.uniform(0, 0.9)
            self.blur.append((start, start + rng.uniform(0.04, 0.15), str(rng.choice(["motion", "defocus"])),
                              rng.uniform(1.0, 3.0), rng.uniform(0, 180)))
        self.light = _wave(rng, 1, rng.uniform(0, 0.25), 0.2, 1.5)
        self.noise_sigma = rng.uniform(0, 4)

    def _make_object(self, rng, style, colours, short) -> _Object:
        side = 64
        texture = make_texture(rng, side, side, style, colours)
        mask = make_mask(rng, side)
        size = float(np.exp(rng.uniform(np.log(12), np.log(0.3 * short))))
        aspect = float(np.exp(rng.uniform(-np.log(2.5), np.log(2.5))))
        centre = (rng.uniform(0.3, 0.7) * self.width, rng.uniform(0.3, 0.7) * self.height)
        return _Object(
            texture=texture, mask=mask, size=size, aspect=aspect,
            path_x=_wave(rng, 3, 0.35 * self.width, 0.3, 2.5),
            path_y=_wave(rng, 3, 0.35 * self.height, 0.3, 2.5),
            centre=centre,
            scale_wave=_wave(rng, 1, rng.uniform(0, 0.5), 0.3, 1.5),
            aspect_wave=_wave(rng, 1, rng.uniform(0, 0.3), 0.3, 1.5),
        )

    # -- geometry -------------------------------------------------------------------------------

    def _u(self, t: int) -> float:
        return t / max(1, self.num_frames - 1)

    def _object_box(self, obj: _Object, t: int) -> np.ndarray:
        u = self._u(t)
        scale = math.exp(_eval_wave(obj.scale_wave, u))
        aspect = obj.aspect * math.exp(_eval_wave(obj.aspect_wave, u))
        w = max(4.0, obj.size * scale * math.sqrt(aspect))
        h = max(4.0, obj.size * scale / math.sqrt(aspect))
        w, h = min(w, 0.9 * self.width), min(h, 0.9 * self.height)
        shake = (_eval_wave(self.shake_x, u), _eval_wave(self.shake_y, u))
        cx = obj.centre[0] + _eval_wave(obj.path_x, u) - shake[0]
        cy = obj.centre[1] + _eval_wave(obj.path_y, u) - shake[1]
        cx = min(max(cx, w / 2), self.width - w / 2)
        cy = min(max(cy, h / 2), self.height - h / 2)
        return np.array([cx - w / 2, cy - h / 2, w, h], dtype=np.float64)

    def box(self, t: int) -> np.ndarray:
        """Ground truth (x, y, w, h) of the target in frame t."""
        return self._object_box(self.target, t)

    def boxes(self) -> np.ndarray:
        return np.stack([self.box(t) for t in range(self.num_frames)])

    def distractor_boxes(self, t: int) -> np.ndarray:
        """(k, 4) boxes (x, y, w, h) of the similar-looking distractors in frame t."""
        return np.array([self._object_box(obj, t) for obj in self.distractors], dtype=np.float64).reshape(-1, 4)

    # -- rendering ------------------------------------------------------------------------------

    def _camera(self, t: int) -> np.ndarray:
        u = self._u(t)
        zoom = math.exp(_eval_wave(self.zoom, u))
        ox = self.margin + _eval_wave(self.pan_x, u) + _eval_wave(self.shake_x, u)
        oy = self.margin + _eval_wave(self.pan_y, u) + _eval_wave(self.shake_y, u)
        cx, cy = (self.width - 1) / 2, (self.height - 1) / 2
        # frame pixel p -> background point offset + centre + (p - centre) / zoom
        return np.array([[1 / zoom, 0, ox + cx - cx / zoom], [0, 1 / zoom, oy + cy - cy / zoom]])

    @staticmethod
    def _paste(frame: np.ndarray, texture: np.ndarray, mask: np.ndarray, box: np.ndarray, opacity: float = 1.0):
        """Composite ``texture`` (alpha ``mask``) stretched onto pixel edges of ``box`` (x, y, w, h)."""
        x, y, w, h = box
        H, W = frame.shape[:2]
        x0, y0 = max(0, int(math.floor(x)) - 1), max(0, int(math.floor(y)) - 1)
        x1, y1 = min(W, int(math.ceil(x + w)) + 1), min(H, int(math.ceil(y + h)) + 1)
        if x1 <= x0 or y1 <= y0:
            return
        side_y, side_x = texture.shape[:2]
        kx, ky = w / side_x, h / side_y
        # patch pixel u -> frame X = (u + 0.5) kx + x - 0.5 - x0 (edges onto the box's edges)
        M = np.array([[kx, 0, 0.5 * kx + x - 0.5 - x0], [0, ky, 0.5 * ky + y - 0.5 - y0]])
        size = (x1 - x0, y1 - y0)
        obj = cv2.warpAffine(texture, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        alpha = cv2.warpAffine(mask, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        alpha = (alpha * opacity)[:, :, None]
        roi = frame[y0:y1, x0:x1].astype(np.float32)
        frame[y0:y1, x0:x1] = (roi * (1 - alpha) + obj.astype(np.float32) * alpha + 0.5).astype(np.uint8)

    def frame(self, t: int) -> np.ndarray:
        """Frame t as (H, W, 3) uint8 BGR."""
        if not 0 <= t < self.num_frames:
            raise IndexError(f"frame {t} outside 0..{self.num_frames - 1}")
        u = self._u(t)
        frame = cv2.warpAffine(self.background, self._camera(t), (self.width, self.height),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
        behind = [d for d in self.distractors if not d.in_front]
        front = [d for d in self.distractors if d.in_front]
        for obj in behind:
            self._paste(frame, obj.texture, obj.mask, self._object_box(obj, t))
        target_box = self.box(t)
        self._paste(frame, self.target.texture, self.target.mask, target_box)
        for obj in front:
            self._paste(frame, obj.texture, obj.mask, self._object_box(obj, t))
        if self.occluder is not None:
            texture, mask, t_mid, duration, size, angle, aspect = self.occluder
            progress = (u - t_mid) / duration  # -0.5 .. 0.5 while crossing
            if abs(progress) < 1.0:
                cx = target_box[0] + target_box[2] / 2 + math.cos(angle) * progress * 2 * size
                cy = target_box[1] + target_box[3] / 2 + math.sin(angle) * progress * 2 * size
                w, h = size * math.sqrt(aspect), size / math.sqrt(aspect)
                self._paste(frame, texture, mask, np.array([cx - w / 2, cy - h / 2, w, h]))
        for start, end, kind, strength, angle in self.blur:
            if start <= u <= end:
                if kind == "motion":
                    length = int(2 * round(strength * 2) + 1)
                    kernel = np.zeros((length, length), dtype=np.float32)
                    kernel[length // 2, :] = 1.0 / length
                    rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), angle, 1.0)
                    kernel = cv2.warpAffine(kernel, rot, (length, length))
                    kernel /= max(kernel.sum(), 1e-6)
                    frame = cv2.filter2D(frame, -1, kernel)
                else:
                    frame = cv2.GaussianBlur(frame, (0, 0), strength)
        gain = 1.0 + _eval_wave(self.light, u)
        noise_rng = np.random.default_rng([self.seed, t, 7])
        noisy = frame.astype(np.float32) * gain
        if self.noise_sigma > 0.5:
            noisy += noise_rng.normal(0, self.noise_sigma, frame.shape).astype(np.float32)
        return np.clip(noisy + 0.5, 0, 255).astype(np.uint8)


def make_sequence(seed: int, num_frames: int = 100, size: Tuple[int, int] = (240, 320)) -> Tuple[np.ndarray, np.ndarray]:
    """A whole synthetic sequence: frames (N, H, W, 3) uint8 BGR and ground truth (N, 4) x,y,w,h."""
    scene = SyntheticScene(seed, num_frames, size)
    frames = np.stack([scene.frame(t) for t in range(num_frames)])
    return frames, scene.boxes()


def write_sequence(folder: Path, frames: np.ndarray, boxes: np.ndarray, quality: int = 95) -> Path:
    """Write a sequence folder (``img/000001.jpg...`` + ``groundtruth.txt``), each file atomically."""
    from hift.io.atomic import write_bytes_atomic, write_text_atomic

    folder = Path(folder)
    (folder / "img").mkdir(parents=True, exist_ok=True)
    for index, frame in enumerate(frames, 1):
        ok, data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:  # pragma: no cover - OpenCV always encodes uint8 BGR
            raise RuntimeError("JPEG encoding failed")
        write_bytes_atomic(folder / "img" / f"{index:06d}.jpg", data.tobytes())
    write_text_atomic(folder / "groundtruth.txt",
                      "".join(",".join(f"{v:.3f}" for v in box) + "\n" for box in boxes))
    return folder


def write_synthetic_set(root: Path, count: int = 8, num_frames: int = 100, size: Tuple[int, int] = (240, 320),
                        seed: int = 1000) -> List[Path]:
    """Write ``count`` sequences ``synthetic_000..`` (seeds ``seed``, ``seed + 1``, ...) under ``root``:
    the fixed validation set a training run evaluates on."""
    folders = []
    for k in range(count):
        frames, boxes = make_sequence(seed + k, num_frames, size)
        folders.append(write_sequence(Path(root) / f"synthetic_{k:03d}", frames, boxes))
    return folders


class SyntheticSource(Source):
    """``num_sequences`` synthetic sequences; sequence i has scene seed derived from (seed, i).

    Frames are rendered on demand; the last few scenes are cached per process.
    """

    def __init__(self, seed: int = 0, num_sequences: int = 64, num_frames: int = 100,
                 size: Tuple[int, int] = (240, 320), name: str = "synthetic", frame_range: int = 100,
                 num_use: int = -1, cache: int = 32):
        super().__init__(name, frame_range, num_use)
        self.seed = int(seed)
        self.num_sequences = int(num_sequences)
        self.num_frames = int(num_frames)
        self.size = tuple(int(v) for v in size)
        self.cache_size = cache
        self._scenes: "OrderedDict[int, SyntheticScene]" = OrderedDict()

    def scene_seed(self, index: int) -> int:
        return int(np.random.SeedSequence([self.seed, index]).generate_state(1)[0])

    def scene(self, index: int) -> SyntheticScene:
        if index in self._scenes:
            self._scenes.move_to_end(index)
            return self._scenes[index]
        scene = SyntheticScene(self.scene_seed(index), self.num_frames, self.size)
        self._scenes[index] = scene
        while len(self._scenes) > self.cache_size:
            self._scenes.popitem(last=False)
        return scene

    def __len__(self) -> int:
        return self.num_sequences

    def track(self, index, rng=None) -> Track:
        scene = self.scene(index)
        return Track(f"synthetic_{index}", [(index, t) for t in range(self.num_frames)], scene.boxes(),
                     np.arange(self.num_frames))

    def load(self, key) -> np.ndarray:
        index, t = key
        return self.scene(index).frame(t)

    def distractors(self, index: int, position: int) -> np.ndarray:
        return self.scene(index).distractor_boxes(position)
