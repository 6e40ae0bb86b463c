"""The score-map overlay of saved videos: HiFTTracker.last_score_map for every backend, the
heat map drawn over the search region, and `hift track --save-video --overlay none|box|score`."""

from __future__ import annotations

import shutil

import numpy as np

from conftest import backends_of, shared_path
from hift.cli.main import main
from hift.io.frames import read_image
from hift.io.overlay import blend_score_map
from hift.io.video import FOURCC, H264, NO_H264_NOTE, AnnotatedVideoWriter

FRAMES = 6


def _gull2():
    root = shared_path("data", "benchmarks", "DTB70", "Gull2")
    paths = sorted((root / "img").iterdir())[:FRAMES]
    first = [float(v) for v in (root / "groundtruth_rect.txt").read_text().split("\n")[0].replace(",", " ").split()]
    return [read_image(p) for p in paths], first, paths


def test_every_backend_exposes_the_same_score_map(tmp_path, one_torch_thread):
    from hift.io.checkpoint import default_weights_path, load_model
    from hift.tracking.tracker import HiFTTracker, TrackerParams

    frames, init, _ = _gull2()
    model = load_model(default_weights_path())
    published = TrackerParams(online_filter=False, template_update=0.0)
    maps = {}
    for name, backend in backends_of(model, tmp_path / "onnx"):
        tracker = HiFTTracker(params=published, backend=backend)
        tracker.init(frames[0], init)
        assert tracker.last_score_map() is None  # nothing seen before the first update
        center = tracker.center.copy()
        box, score = tracker.update(frames[1])
        seen = tracker.last_score_map()
        assert seen.scores.shape == (11, 11) and seen.score == score
        x, y, w, h = seen.region
        assert np.allclose([x + w / 2, y + h / 2], center, atol=1e-6) and w == h > max(init[2:])  # about the old centre
        # the best cell lies under the new box centre (the published tracker moves to it, damped only in size)
        row, col = np.unravel_index(np.argmax(seen.scores), seen.scores.shape)
        cell = w / 11
        peak = np.array([x + (col + 0.5) * cell, y + (row + 0.5) * cell])
        assert np.linalg.norm(peak - np.array([box[0] + box[2] / 2, box[1] + box[3] / 2])) < 2 * cell
        maps[name] = seen.scores
    for name, scores in maps.items():
        assert np.allclose(scores, maps["eager"], atol=1e-3), name


def test_heat_map_lies_over_the_region_hot_where_the_score_is():
    frame = np.full((100, 120, 3), 128, np.uint8)
    scores = np.zeros((5, 5))
    scores[0, 4] = 1.0  # hot at the top right cell
    out = blend_score_map(frame, scores, (20, 30, 50, 50), opacity=0.5)
    assert (out[:29] == 128).all() and (out[:, :19] == 128).all() and (out[81:] == 128).all()  # outside: untouched
    top_right, bottom_left = out[35, 65].astype(int), out[75, 25].astype(int)
    assert top_right[2] > top_right[0] + 40 and bottom_left[0] > bottom_left[2] + 40  # red (BGR) vs blue
    edge = blend_score_map(frame, scores, (-25, -25, 50, 50))  # half outside the frame: clipped, no error
    assert edge.shape == frame.shape and (edge[30:] == 128).all()


def video_frames(path):
    """Every frame of a video file, decoded, as int arrays."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame.astype(int))
    capture.release()
    return frames


def test_track_writes_the_score_overlay(tmp_path, capsys):
    _, init, paths = _gull2()
    clip = tmp_path / "clip"
    clip.mkdir()
    for path in paths:
        shutil.copy(path, clip / path.name)
    videos = {}
    for overlay in ("none", "box", "score"):
        videos[overlay] = tmp_path / f"{overlay}.mp4"
        assert main(["track", str(clip), "--init", ",".join(map(str, init)), "--save-video", str(videos[overlay]),
                     "--overlay", overlay, "--boxes", str(tmp_path / f"{overlay}.txt"), "--quiet",
                     "--threads", "1"]) == 0
    err = capsys.readouterr().err
    probe = AnnotatedVideoWriter(tmp_path / "probe.mp4")
    probe.write(np.zeros((32, 32, 3), np.uint8))
    probe.close()
    assert probe.codec in (H264, FOURCC) and (probe.codec == FOURCC) == bool(probe.codec_note)
    assert (NO_H264_NOTE in err) == (probe.codec == FOURCC)  # the user is told when it is not H.264
    decoded = {k: video_frames(v) for k, v in videos.items()}
    assert all(len(frames) == FRAMES for frames in decoded.values())
    x, y = int(init[0]), int(init[1])
    # beyond the captions (top left), the box and the map: the same picture in all three
    far = np.s_[400:, 900:]
    for k in ("box", "score"):
        assert np.abs(decoded[k][3][far] - decoded["none"][3][far]).mean() < 3
    near = np.s_[max(y - 40, 0):y + 40, max(x - 40, 0):x + 40]  # around the target: the heat map is drawn
    assert np.abs(decoded["score"][3][near] - decoded["box"][3][near]).mean() > 15
    assert np.abs(decoded["score"][0][near] - decoded["box"][0][near]).mean() < 3  # frame 1: no map yet
