"""Drawing what a tracker saw over a frame, for saved videos and the live window alike: the box,
the score map as a heat map, and captions (frame number, score, speed, backend, a legend).

Captions are white text on a dark panel, so they read on any footage (green fields included);
colours are BGR, as OpenCV frames are.
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np

OVERLAYS = ("none", "box", "score")
MAP_OPACITY = 0.45
WHITE = (255, 255, 255)
PANEL = (24, 24, 24)  # the caption panel: white on it has a contrast ratio of about 17
TRACKER_COLOUR = (0, 255, 0)  # hift's box; the plots and the report draw hift in the same green
GROUND_TRUTH_COLOUR = WHITE
MAP_NAME = "classification score"  # what the heat map is: the network's score, before window and penalty
STARTING = "starting: loading the model"
OVERLAY_HELP = ("what --save-video draws beside the frame number and score: none, box (default) or score (the box "
                "and HiFT's classification score map over the search region, a heat map; --show draws it too)")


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


def caption_scale(frame_height: int) -> float:
    """Font scale of the captions for a frame ``frame_height`` pixels high (0.4 to 1.0)."""
    return max(0.4, min(1.0, frame_height / 720))


def draw_label(canvas: np.ndarray, text: str, left: int, top: int, scale: float,
               colour=WHITE) -> Tuple[int, int]:
    """In place: ``text`` in ``colour`` on a filled dark panel whose top-left corner is (left, top);
    returns the panel's (right, bottom). One stroke, no shadow: a thicker shadow stroke advances
    wider than the text and drifts off it (the doubled look of small frames)."""
    import cv2

    font, thickness = cv2.FONT_HERSHEY_SIMPLEX, max(1, int(round(scale * 2)))
    (width, height), baseline = cv2.getTextSize(text, font, scale, thickness)
    pad = max(2, int(round(4 * scale)))
    right, bottom = left + width + 2 * pad, top + height + baseline + 2 * pad
    cv2.rectangle(canvas, (left, top), (right, bottom), PANEL, cv2.FILLED)
    cv2.putText(canvas, text, (left + pad, top + pad + height), font, scale, colour, thickness, cv2.LINE_AA)
    return right, bottom


def caption_lines(frame_number: int, score: Optional[float] = None, fps: Optional[float] = None,
                  backend: str = "", status: str = "") -> List[str]:
    """The caption's lines: ``frame N  score S``; then ``F FPS  backend`` where either is known;
    then ``status`` (e.g. :data:`STARTING`) where given."""
    lines = [f"frame {frame_number}" + (f"  score {score:.3f}" if score is not None and np.isfinite(score) else "")]
    speed = " ".join(part for part in (f"{fps:.1f} FPS" if fps else "", backend) if part)
    if speed:
        lines.append(speed)
    if status:
        lines.append(status)
    return lines


def draw_caption(canvas: np.ndarray, lines: Sequence[str],
                 legend: Sequence[Tuple[str, Tuple[int, int, int]]] = ()) -> None:
    """In place, at the top left and sized to the frame: ``lines`` one under the other, then a
    legend of (label, BGR colour) entries, each a swatch of the colour and its label in white."""
    import cv2

    scale = caption_scale(canvas.shape[0])
    gap = max(1, int(round(3 * scale)))
    top = gap
    for line in lines:
        top = draw_label(canvas, line, gap, top, scale)[1] + gap
    for label, colour in legend:
        right, bottom = draw_label(canvas, label, gap, top, scale * 0.8)
        side = bottom - top
        swatch = (right + gap, top, right + gap + side, bottom)
        cv2.rectangle(canvas, swatch[:2], swatch[2:], PANEL, cv2.FILLED)
        inset = max(2, side // 5)
        cv2.rectangle(canvas, (swatch[0] + inset, swatch[1] + inset), (swatch[2] - inset, swatch[3] - inset),
                      colour, max(1, int(round(2 * scale))))
        top = bottom + gap


def map_legend(scores: np.ndarray) -> str:
    """The heat map's legend: which map it is and the range of its colours (blue to red)."""
    return f"map: {MAP_NAME} {float(np.min(scores)):.2f}-{float(np.max(scores)):.2f} (blue-red)"


def draw_box(frame: np.ndarray, box: Sequence[float], colour=(0, 255, 0), thickness: int = 2) -> None:
    """Draw an (x, y, w, h) box in place; non-finite boxes are skipped."""
    import cv2

    if not np.all(np.isfinite(box)):
        return
    x, y, w, h = (int(round(v)) for v in box)
    cv2.rectangle(frame, (x, y), (x + w, y + h), colour, thickness)


def render_view(frame: np.ndarray, box: Optional[Sequence[float]] = None, frame_number: int = 1,
                score: Optional[float] = None, *, ground_truth: Optional[Sequence[float]] = None,
                score_map=None, fps: Optional[float] = None, backend: str = "", status: str = "",
                tracker_label: str = "hift") -> np.ndarray:
    """A copy of ``frame`` with what the live window and saved videos show: the heat map of
    ``score_map`` (a :class:`hift.tracking.tracker.ScoreMap`) where given, the ground truth (white,
    thin) and the box (green), and the caption of :func:`caption_lines` with a legend."""
    canvas = frame.copy() if score_map is None else blend_score_map(frame, score_map.scores, score_map.region)
    legend = []
    if box is not None:
        legend.append((tracker_label, TRACKER_COLOUR))
    if ground_truth is not None:
        draw_box(canvas, ground_truth, GROUND_TRUTH_COLOUR, 1)
        legend.append(("ground truth", GROUND_TRUTH_COLOUR))
    if box is not None:
        draw_box(canvas, box, TRACKER_COLOUR, 2)
    lines = caption_lines(frame_number, score, fps, backend, status)
    if score_map is not None:
        lines.append(map_legend(score_map.scores))
    draw_caption(canvas, lines, legend)
    return canvas


def seen_by(tracker):
    """The tracker's last score map (:meth:`HiFTTracker.last_score_map`), None where it has none."""
    return tracker.last_score_map() if callable(getattr(tracker, "last_score_map", None)) else None


def write_overlaid(writer, overlay: str, tracker, frame: np.ndarray, box: Sequence[float],
                   ground_truth: Optional[Sequence[float]] = None) -> None:
    """Write ``frame`` to the video ``writer`` with ``overlay``: ``none`` (the frame, its number and
    score), ``box`` (and the box) or ``score`` (and the tracker's last score map, where it has one);
    the ground truth where given."""
    seen = seen_by(tracker)
    writer.write(frame, None if overlay == "none" else box, ground_truth,
                 score=None if seen is None else seen.score, score_map=seen if overlay == "score" else None)
