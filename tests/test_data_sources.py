"""Every data source on tiny fabricated layouts."""

import json
import math

import cv2
import numpy as np
import pytest

from hift.config import from_dict
from hift.data.sources import SourceConfig, Track, build_source, read_box_lines
from hift.errors import ConfigError, InputError
from hift.tracking.crop import context_size


def write_jpg(path, size=(48, 64), value=None, seed=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (size[0], size[1], 3), dtype=np.uint8) if value is None else \
        np.full((size[0], size[1], 3), value, np.uint8)
    assert cv2.imwrite(str(path), image)
    return path


def boxes_of(source):
    return [source.track(i).boxes for i in range(len(source))]


def test_crop511_cache(tmp_path):
    root = tmp_path / "vid" / "crop511"
    for name in ("000000.00", "000001.00", "000003.00", "000005.01"):
        write_jpg(root / "a" / "b" / f"{name}.x.jpg", (511, 511))
    meta = {"a/b": {"00": {"000000": [10, 20, 50, 40], "000001": [12, 20, 52, 40], "000003": [0, 0, 0, 5],
                           "000004": [12, 20, 52, 40], "frames": [0, 1]},
                    "01": {"000005": [5, 5, 25, 65]}},
            "empty": {"00": {"000000": [3, 3, 3, 9]}}}
    (tmp_path / "vid" / "train.json").write_text(json.dumps(meta))
    source = build_source(SourceConfig(kind="crop511", root=str(root)))  # annotation: ../train.json
    assert len(source) == 2 and source.is_video
    track = source.track(0)
    assert list(track.frame_ids) == [0, 1, 4]  # zero-area box and non-digit key dropped
    w, h = 40.0, 20.0
    scale = 127 / context_size(w, h)
    x, y, bw, bh = track.boxes[0]
    assert bw == pytest.approx(w * scale) and bh == pytest.approx(h * scale)
    assert x + (bw - 1) / 2 == pytest.approx(255) and y + (bh - 1) / 2 == pytest.approx(255)
    assert track.frames[0].endswith("a/b/000000.00.x.jpg")
    assert source.read(track.frames[0]).shape == (511, 511, 3)
    assert source.read(track.frames[2]) is None and source.skipped == 1  # 000004 was never cropped
    assert source.track(1).frames[0].endswith("000005.01.x.jpg")
    # a cache of single frames (COCO) is an image source
    (tmp_path / "coco.json").write_text(json.dumps({"img1": {"00": {"000000": [1, 1, 9, 9]}}}))
    single = build_source(SourceConfig(kind="crop511", root=str(root), annotation=str(tmp_path / "coco.json")))
    assert not single.is_video


def test_got10k(tmp_path):
    root = tmp_path / "got"
    (root).mkdir()
    (root / "list.txt").write_text("GOT-10k_Train_000001\nGOT-10k_Train_000002\n")
    for seq in ("GOT-10k_Train_000001", "GOT-10k_Train_000002"):
        for k in range(1, 4):
            write_jpg(root / seq / f"{k:08d}.jpg")
        (root / seq / "groundtruth.txt").write_text("1,2,10,12\n2,3,10,12\n3,4,11,13\n")
    (root / "GOT-10k_Train_000001" / "absence.label").write_text("0\n1\n0\n")
    source = build_source(SourceConfig(kind="got10k", root=str(root)))
    assert len(source) == 2
    track = source.track(0)
    assert len(track) == 3 and list(track.visible()) == [0, 2]
    assert np.isnan(track.boxes[1]).all()
    np.testing.assert_array_equal(track.boxes[2], [3, 4, 11, 13])
    assert list(source.track(1).visible()) == [0, 1, 2]
    assert source.read(track.frames[0]).shape == (48, 64, 3)


def test_lasot(tmp_path):
    root = tmp_path / "lasot"
    for seq in ("cat-1", "cat-2"):
        for k in range(1, 5):
            write_jpg(root / "cat" / seq / "img" / f"{k:08d}.jpg")
        (root / "cat" / seq / "groundtruth.txt").write_text("1,2,10,12\n2,3,10,12\n3,4,11,13\n4,5,11,13\n")
    (root / "cat" / "cat-1" / "full_occlusion.txt").write_text("0,0,1,0")
    (root / "cat" / "cat-1" / "out_of_view.txt").write_text("0,1,0,0")
    source = build_source(SourceConfig(kind="lasot", root=str(root)))
    assert len(source) == 2
    assert list(source.track(0).visible()) == [0, 3]
    assert source.track(0).name == "cat/cat-1"
    (tmp_path / "training_set.txt").write_text("cat-2\n")
    only = build_source(SourceConfig(kind="lasot", root=str(root), split=str(tmp_path / "training_set.txt")))
    assert len(only) == 1 and only.track(0).name == "cat/cat-2"


def test_coco_instances(tmp_path):
    write_jpg(tmp_path / "train2017" / "000000000001.jpg")
    write_jpg(tmp_path / "train2017" / "000000000002.jpg")
    meta = {"images": [{"id": 1, "file_name": "000000000001.jpg"}, {"id": 2, "file_name": "000000000002.jpg"}],
            "annotations": [{"image_id": 1, "bbox": [1, 2, 20, 10], "iscrowd": 0},
                            {"image_id": 1, "bbox": [5, 5, 30, 30], "iscrowd": 1},
                            {"image_id": 2, "bbox": [5, 5, 0.5, 30], "iscrowd": 0},
                            {"image_id": 2, "bbox": [3, 4, 8, 9], "iscrowd": 0}]}
    (tmp_path / "instances.json").write_text(json.dumps(meta))
    source = build_source(SourceConfig(kind="coco", root=str(tmp_path / "train2017"),
                                       annotation=str(tmp_path / "instances.json")))
    assert len(source) == 2 and not source.is_video
    np.testing.assert_array_equal(source.track(1).boxes, [[3, 4, 8, 9]])
    assert source.read(source.track(1).frames[0]) is not None


def test_sequence_folder_with_nan_and_variants(tmp_path):
    root = tmp_path / "seqs"
    for k in range(1, 4):
        write_jpg(root / "one" / "img" / f"{k:06d}.jpg")
        write_jpg(root / "two" / f"{k:05d}.png")
    (root / "one" / "groundtruth.txt").write_text("1,2,10,12\nnan,nan,nan,nan\n3,4,11,13\n")
    (root / "two" / "groundtruth_rect.txt").write_text("1\t2\t10\t12\n2 3 0 12\n3,4,11,13\n")
    (root / "not_a_sequence").mkdir()
    source = build_source(SourceConfig(kind="sequences", root=str(root)))
    assert len(source) == 2
    assert list(source.track(0).visible()) == [0, 2]
    assert list(source.track(1).visible()) == [0, 2]  # zero width = absent
    assert source.read(source.track(1).frames[0]).shape == (48, 64, 3)
    bad = tmp_path / "bad.txt"
    bad.write_text("1,2,3,4\n1,2,x,4\n")
    with pytest.raises(InputError, match=r"bad.txt:2"):
        read_box_lines(bad)


def test_image_boxes_json(tmp_path):
    write_jpg(tmp_path / "imgs" / "a.jpg")
    write_jpg(tmp_path / "imgs" / "b.jpg")
    entries = [{"file": "imgs/a.jpg", "boxes": [[1, 2, 10, 12], [5, 5, 3, 0]]},
               {"file": "imgs/b.jpg", "boxes": [[3, 4, 8, 9], [0, 0, 20, 20]]}]
    (tmp_path / "annotations.json").write_text(json.dumps(entries))
    source = build_source(SourceConfig(kind="image_boxes", annotation=str(tmp_path / "annotations.json")))
    assert len(source) == 3 and not source.is_video
    np.testing.assert_array_equal(source.track(2).boxes, [[0, 0, 20, 20]])
    assert source.read(source.track(0).frames[0]) is not None
    (tmp_path / "broken.json").write_text(json.dumps([{"file": "x.jpg"}]))
    with pytest.raises(InputError, match="entry 0"):
        build_source(SourceConfig(kind="image_boxes", annotation=str(tmp_path / "broken.json")))


def test_look_alikes_are_the_other_boxes_of_the_same_image_and_class(tmp_path):
    write_jpg(tmp_path / "a.jpg")
    write_jpg(tmp_path / "b.jpg")
    entries = [{"file": "a.jpg", "boxes": [[1, 2, 10, 12], [20, 5, 8, 8], [30, 30, 9, 9]],
                "labels": ["sheep", "dog", "sheep"]},
               {"file": "b.jpg", "boxes": [[3, 4, 8, 9], [0, 0, 20, 20]]}]  # no labels: every box alike
    (tmp_path / "annotations.json").write_text(json.dumps(entries))
    source = build_source(SourceConfig(kind="image_boxes", annotation=str(tmp_path / "annotations.json")))
    np.testing.assert_array_equal(source.distractors(0, 0), [[30, 30, 9, 9]])
    assert source.distractors(1, 0).shape == (0, 4)  # the only dog
    np.testing.assert_array_equal(source.distractors(2, 0), [[1, 2, 10, 12]])
    np.testing.assert_array_equal(source.distractors(3, 0), [[0, 0, 20, 20]])
    synthetic = build_source(SourceConfig(kind="synthetic", seed=0, num_sequences=8, num_frames=10))
    counts = [len(synthetic.distractors(i, 4)) for i in range(8)]
    assert counts == [len(synthetic.scene(i).distractors) for i in range(8)] and max(counts) > 0
    sequences = tmp_path / "seqs" / "one"
    write_jpg(sequences / "img" / "000001.jpg")
    (sequences / "groundtruth.txt").write_text("1,2,10,12\n")
    assert build_source(SourceConfig(kind="sequences", root=str(sequences.parent))).distractors(0, 0).shape == (0, 4)


def test_images_without_boxes_draw_regions(tmp_path):
    for name in ("a.jpg", "b.jpg"):
        write_jpg(tmp_path / "photos" / name)
    (tmp_path / "index.json").write_text(json.dumps([{"file": "a.jpg"}, {"file": "b.jpg"}]))
    for cfg in (SourceConfig(kind="images", annotation=str(tmp_path / "index.json"), root=str(tmp_path / "photos")),
                SourceConfig(kind="images", root=str(tmp_path / "photos"))):
        source = build_source(cfg)
        assert len(source) == 2 and not source.is_video
        regions = [source.track(0, np.random.default_rng(k)) for k in range(50)]
        assert all(t.relative for t in regions)
        boxes = np.concatenate([t.boxes for t in regions])
        assert (boxes[:, :2] >= 0).all() and (boxes[:, 0] + boxes[:, 2] <= 1).all() and (boxes[:, 1] + boxes[:, 3] <= 1).all()
        area = boxes[:, 2] * boxes[:, 3]
        assert area.min() > 0.01 and area.max() < 0.3 and np.ptp(area) > 0.05
        np.testing.assert_array_equal(source.track(1, np.random.default_rng(3)).boxes,
                                      source.track(1, np.random.default_rng(3)).boxes)


def test_corrupt_and_missing_images_are_skipped_and_counted(tmp_path):
    root = tmp_path / "seqs"
    write_jpg(root / "s" / "img" / "000001.jpg")
    (root / "s" / "img" / "000002.jpg").write_bytes(b"\xff\xd8 this is not a jpeg")
    (root / "s" / "img" / "000003.jpg").write_bytes(b"")
    (root / "s" / "groundtruth.txt").write_text("1,2,10,12\n1,2,10,12\n1,2,10,12\n")
    source = build_source(SourceConfig(kind="sequences", root=str(root)))
    frames = source.track(0).frames
    assert source.read(frames[0]) is not None
    assert source.read(frames[1]) is None and source.read(frames[2]) is None
    assert source.read(str(root / "s" / "img" / "missing.jpg")) is None
    assert source.skipped == 3


def test_source_config_is_strict_and_checked(tmp_path):
    cfg = from_dict(SourceConfig, {"kind": "synthetic", "num_sequences": 3, "num_frames": 5})
    assert cfg.num_sequences == 3
    with pytest.raises(ConfigError, match="frame_rnage"):
        from_dict(SourceConfig, {"kind": "sequences", "frame_rnage": 3})
    with pytest.raises(ConfigError, match="kind"):
        from_dict(SourceConfig, {"kind": "vot"})
    with pytest.raises(InputError, match="needs 'root'"):
        build_source(SourceConfig(kind="got10k"))
    with pytest.raises(InputError, match="no such"):
        build_source(SourceConfig(kind="sequences", root=str(tmp_path / "nothing")))


def test_track_visibility():
    track = Track("t", ["a", "b", "c", "d"], np.array([[0, 0, 5, 5], [np.nan] * 4, [0, 0, 0, 5], [1, 1, 2, 2.0]]),
                  np.arange(4))
    assert list(track.visible()) == [0, 3]
    assert not math.isnan(track.boxes[0, 0])


def test_sequence_frames_in_natural_order_without_hidden_files(tmp_path):
    """Frame i meets ground-truth row i as in ``hift track`` and the benchmark readers: 2.jpg
    before 10.jpg (string order would put 10 second), macOS's ._1.jpg not a frame."""
    root = tmp_path / "seqs"
    for k in range(1, 12):
        write_jpg(root / "one" / "img" / f"{k}.jpg", value=k)
    (root / "one" / "img" / "._1.jpg").write_bytes(b"\x00\x05\x16\x07 AppleDouble")
    (root / "one" / "groundtruth.txt").write_text("".join(f"{k},2,10,12\n" for k in range(1, 12)))
    track = build_source(SourceConfig(kind="sequences", root=str(root))).track(0)
    assert [name.rsplit("/", 1)[-1] for name in map(str, track.frames)] == [f"{k}.jpg" for k in range(1, 12)]
