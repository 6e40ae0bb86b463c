"""Drawing what a tracker saw over a frame: its score map as a heat map, a legend, the frame
number and the score (for saved videos, as in the HiFT paper's confidence-map figures)."""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import numpy as np

OVERLAYS = ("none", "box", "score")
MAP_OPACITY = 0.45


def blend_score_map(frame: np.ndarray, scores: np.ndarray, region: Sequence[float],
                    opacity: float = MAP_OPACITY) -> np.ndarray:
    """A copy of ``frame`` with ``scores`` (rows, cols) resampled over ``region`` (x, y, w, h in
    frame pixels) as a JET heat map (blue low, red high), blended with ``opacity``; the part of
    the region outside the frame is dropped."""
    import cv2

    canvas = frame.copy()
    x, y, w, h = (float(v) for v in region)
    width, height = max(1, int(round(w))), max(1, int(round(h)))
    low, high = float(np.min(scores)), float(np.max(scores))
    normalised = (np.asarray(scores, dtype=np.float64) - low) / (high - low) if high > low else np.zeros_like(scores)
    resized = cv2.resize(normalised.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
    colours = cv2.applyColorMap(np.clip(resized * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)
    left, top = int(round(x)), int(round(y))
    x0, y0 = max(left, 0), max(top, 0)
    x1, y1 = min(left + width, frame.shape[1]), min(top + height, frame.shape[0])
    if x1 <= x0 or y1 <= y0:
        return canvas
    patch = colours[y0 - top:y1 - top, x0 - left:x1 - left]
    canvas[y0:y1, x0:x1] = cv2.addWeighted(canvas[y0:y1, x0:x1], 1 - opacity, patch, opacity, 0)
    cv2.rectangle(canvas, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 255), 1)
    return canvas


def _text(canvas, text: str, origin: Tuple[int, int], scale: float, colour=(255, 255, 255)) -> None:
    import cv2

    thickness = max(1, int(round(scale * 2)))
    cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)


def draw_caption(canvas: np.ndarray, frame_number: int, score: Optional[float],
                 legend: Sequence[Tuple[str, Tuple[int, int, int]]] = ()) -> None:
    """In place: ``frame N`` and the score at the top left, a legend of (label, BGR colour)
    entries under it; sized to the frame."""
    import cv2

    scale = max(0.4, min(1.0, canvas.shape[0] / 720))
    line = int(round(30 * scale))
    caption = f"frame {frame_number}" + (f"  score {score:.3f}" if score is not None and np.isfinite(score) else "")
    _text(canvas, caption, (8, line), scale)
    for k, (label, colour) in enumerate(legend, start=1):
        top = line * k + int(round(10 * scale))
        cv2.rectangle(canvas, (8, top), (8 + line, top + int(line * 0.6)), colour, max(1, int(round(2 * scale))))
        _text(canvas, label, (16 + line, top + int(line * 0.6)), scale * 0.8, colour)


def write_overlaid(writer, overlay: str, tracker, frame: np.ndarray, box: Sequence[float]) -> None:
    """Write ``frame`` to the video ``writer`` with ``overlay``: ``none`` (the frame, its number and
    score), ``box`` (and the box) or ``score`` (and the tracker's last score map, where it has one)."""
    seen = tracker.last_score_map() if callable(getattr(tracker, "last_score_map", None)) else None
    if overlay == "score" and seen is not None:
        frame = blend_score_map(frame, seen.scores, seen.region)
    writer.write(frame, None if overlay == "none" else box, score=None if seen is None else seen.score)
