"""Procedural synthetic sequences: deterministic, varied, and with a findable target."""

import numpy as np

from hift.data.sources import SourceConfig, build_source
from hift.data.synthetic import SyntheticScene, make_sequence, write_synthetic_set
from hift.io.frames import read_image


def test_make_sequence_is_deterministic_and_well_formed():
    frames, boxes = make_sequence(11, 12, (120, 160))
    again, boxes_again = make_sequence(11, 12, (120, 160))
    assert frames.shape == (12, 120, 160, 3) and frames.dtype == np.uint8
    assert boxes.shape == (12, 4) and boxes.dtype == np.float64
    np.testing.assert_array_equal(frames, again)
    np.testing.assert_array_equal(boxes, boxes_again)
    other, other_boxes = make_sequence(12, 12, (120, 160))
    assert not np.array_equal(frames, other) and not np.array_equal(boxes, other_boxes)
    x, y, w, h = boxes.T
    assert (x >= 0).all() and (y >= 0).all() and (x + w <= 160 + 1e-9).all() and (y + h <= 120 + 1e-9).all()
    assert (w >= 4).all() and (h >= 4).all()


def test_frames_render_independently_of_order():
    scene = SyntheticScene(5, 30, (96, 128))
    late = scene.frame(29)
    fresh = SyntheticScene(5, 30, (96, 128))
    for t in range(29):
        fresh.frame(t)
    np.testing.assert_array_equal(late, fresh.frame(29))


def test_sequences_move_change_scale_and_show_the_target():
    motion, scale_change, aspect_change, contrast = [], [], [], []
    for seed in range(12):
        frames, boxes = make_sequence(seed, 40, (120, 160))
        centres = boxes[:, :2] + boxes[:, 2:] / 2
        motion.append(np.linalg.norm(centres[-1] - centres[0]) + np.abs(np.diff(centres, axis=0)).sum())
        area = boxes[:, 2] * boxes[:, 3]
        scale_change.append(area.max() / area.min())
        ratio = boxes[:, 2] / boxes[:, 3]
        aspect_change.append(ratio.max() / ratio.min())
        # the target region looks different from the frame around it (it can be tracked)
        x, y, w, h = boxes[0]
        inside = frames[0][int(y) + 1:int(y + h) - 1, int(x) + 1:int(x + w) - 1].reshape(-1, 3).mean(0)
        contrast.append(np.abs(inside - frames[0].reshape(-1, 3).mean(0)).max())
    assert min(motion) > 5
    assert max(scale_change) > 1.5 and max(aspect_change) > 1.3
    assert np.median(contrast) > 10


def test_scene_has_camera_motion_and_occasional_occlusion_and_blur():
    occluded = blurred = 0
    for seed in range(20):
        scene = SyntheticScene(seed, 50, (96, 128))
        occluded += scene.occluder is not None
        blurred += len(scene.blur) > 0
        assert not np.allclose(scene._camera(0), scene._camera(49))
    assert 3 <= occluded <= 19 and 3 <= blurred <= 19


def test_synthetic_source_and_written_set(tmp_path):
    source = build_source(SourceConfig(kind="synthetic", seed=3, num_sequences=4, num_frames=10,
                                       frame_height=72, frame_width=96))
    assert len(source) == 4 and source.is_video
    track = source.track(2)
    assert len(track) == 10 and list(track.visible()) == list(range(10))
    frame = source.read(track.frames[7])
    assert frame.shape == (72, 96, 3)
    scene = SyntheticScene(source.scene_seed(2), 10, (72, 96))
    np.testing.assert_array_equal(frame, scene.frame(7))
    np.testing.assert_array_equal(track.boxes, scene.boxes())
    folders = write_synthetic_set(tmp_path, count=2, num_frames=5, size=(72, 96), seed=50)
    seqs = build_source(SourceConfig(kind="sequences", root=str(tmp_path)))
    assert len(seqs) == 2 and [f.name for f in folders] == ["synthetic_000", "synthetic_001"]
    frames, boxes = make_sequence(50, 5, (72, 96))
    np.testing.assert_allclose(seqs.track(0).boxes, boxes, atol=5e-4)
    decoded = read_image(seqs.track(0).frames[3]).astype(int)
    assert np.abs(decoded - frames[3]).mean() < 4  # JPEG quality 95
