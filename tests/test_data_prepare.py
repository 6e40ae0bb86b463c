"""``hift prepare`` on tiny fabricated raw layouts: crops, json, and the cache reads back right."""

import json

import cv2
import numpy as np
import pytest

from hift.cli.main import main
from hift.data.prepare import list_jobs, prepare
from hift.data.sources import Crop511Source

BOX = (101.0, 61.0, 40.0, 24.0)  # x, y, w, h of the green target in every fabricated frame


def frame(path, seed=0, box=BOX, size=(200, 300)):
    path.parent.mkdir(parents=True, exist_ok=True)
    image = (np.random.default_rng(seed).random((size[0], size[1], 3)) * 60).astype(np.uint8)
    x, y, w, h = (int(v) for v in box)
    image[y:y + h, x:x + w] = (0, 255, 0)
    assert cv2.imwrite(str(path), image)


def green_extent(image):
    ys, xs = np.nonzero((image[:, :, 1] > 127) & (image[:, :, 2] < 127))
    return np.array([xs.min(), ys.min(), xs.max(), ys.max()], dtype=np.float64)


def check_cache(out, expected_tracks):
    """Read the cache back; for every crop of the green target, the reader's box is on the green pixels."""
    meta = json.loads((out / "train.json").read_text())
    source = Crop511Source(out / "crop511", out / "train.json")
    assert len(source) == expected_tracks
    x, y, w, h = BOX
    checked = 0
    for index in range(len(source)):
        track = source.track(index)
        video, track_id = track.name.rsplit("/", 1)
        for position in track.visible():
            original = meta[video][track_id][f"{track.frame_ids[position]:06d}"]
            image = source.read(track.frames[position])
            assert image.shape == (511, 511, 3)
            if not np.allclose(original, [x, y, x + w, y + h], atol=1e-6):
                continue
            bx, by, bw, bh = track.boxes[position]
            # pixel centres inside the box edges are green
            np.testing.assert_allclose(green_extent(image), [bx, by, bx + bw - 1, by + bh - 1], atol=1.5)
            checked += 1
    assert checked
    return meta


def test_got10k_and_rerun_keeps_crops(tmp_path):
    root = tmp_path / "GOT-10k" / "train"
    (root).mkdir(parents=True)
    (root / "list.txt").write_text("GOT-10k_Train_000001\n")
    seq = root / "GOT-10k_Train_000001"
    for k in range(1, 4):
        frame(seq / f"{k:08d}.jpg", seed=k)
    (seq / "groundtruth.txt").write_text("\n".join(",".join(str(v) for v in BOX) for _ in range(3)) + "\n")
    (seq / "absence.label").write_text("0\n1\n0\n")
    out = tmp_path / "got_cache"
    summary = prepare("got10k", tmp_path / "GOT-10k", out, workers=1, progress=False)
    assert (summary.videos, summary.written, summary.kept, summary.unreadable) == (1, 2, 0, 0)
    assert sorted(p.name for p in (out / "crop511" / "GOT-10k_Train_000001").iterdir()) == \
        ["000000.00.x.jpg", "000002.00.x.jpg"]
    meta = check_cache(out, 1)
    x, y, w, h = BOX
    assert meta["GOT-10k_Train_000001"]["00"]["000002"] == [x, y, x + w, y + h]
    again = prepare("got10k", tmp_path / "GOT-10k", out, workers=1, progress=False)
    assert (again.written, again.kept) == (0, 2)
    assert json.loads((out / "train.json").read_text()) == meta


def test_lasot(tmp_path):
    # LaSOT: frame 2 fully occluded, frame 3 out of view
    lasot = tmp_path / "LaSOT"
    for k in range(1, 5):
        frame(lasot / "cat" / "cat-1" / "img" / f"{k:08d}.jpg", seed=k)
    (lasot / "cat" / "cat-1" / "groundtruth.txt").write_text("\n".join(",".join(map(str, BOX)) for _ in range(4)))
    (lasot / "cat" / "cat-1" / "full_occlusion.txt").write_text("0,1,0,0")
    (lasot / "cat" / "cat-1" / "out_of_view.txt").write_text("0,0,1,0")
    out = tmp_path / "lasot_cache"
    assert prepare("lasot", lasot, out, workers=1, progress=False).written == 2
    assert set(json.loads((out / "train.json").read_text())["cat/cat-1"]["00"]) == {"000000", "000003"}
    check_cache(out, 1)


def test_coco(tmp_path):
    # COCO: two objects in one image (two tracks), a crowd box skipped, one unreadable image
    coco = tmp_path / "coco"
    frame(coco / "train2017" / "000000000007.jpg")
    (coco / "train2017" / "000000000008.jpg").write_bytes(b"not an image")
    instances = {"images": [{"id": 7, "file_name": "000000000007.jpg"}, {"id": 8, "file_name": "000000000008.jpg"}],
                 "annotations": [{"image_id": 7, "bbox": list(BOX), "iscrowd": 0},
                                 {"image_id": 7, "bbox": [10, 20, 30, 40], "iscrowd": 0},
                                 {"image_id": 7, "bbox": [0, 0, 50, 50], "iscrowd": 1},
                                 {"image_id": 8, "bbox": [1, 1, 20, 20], "iscrowd": 0}]}
    (coco / "annotations").mkdir()
    (coco / "annotations" / "instances_train2017.json").write_text(json.dumps(instances))
    out = tmp_path / "coco_cache"
    summary = prepare("coco", coco, out, workers=1, progress=False)
    assert (summary.written, summary.unreadable) == (2, 1)
    meta = json.loads((out / "train.json").read_text())
    assert set(meta) == {"train2017/000000000007"} and set(meta["train2017/000000000007"]) == {"00", "01"}
    source = Crop511Source(out / "crop511", out / "train.json")
    assert not source.is_video
    image = source.read(source.track(0).frames[0])
    x, y, w, h = source.track(0).boxes[0]
    np.testing.assert_allclose(green_extent(image), [x, y, x + w - 1, y + h - 1], atol=1.5)


def test_vid(tmp_path):
    # ImageNet VID: XML per frame, two tracks in frame 0
    vid = tmp_path / "ILSVRC2015"
    video = "ILSVRC2015_VID_train_0000/ILSVRC2015_train_00000000"
    x, y, w, h = BOX
    for k in range(2):
        frame(vid / "Data" / "VID" / "train" / video / f"{k:06d}.JPEG", seed=k)
        objects = f"<object><trackid>0</trackid><bndbox><xmax>{x + w:g}</xmax><xmin>{x:g}</xmin>" \
                  f"<ymax>{y + h:g}</ymax><ymin>{y:g}</ymin></bndbox></object>"
        if k == 0:
            objects += "<object><trackid>3</trackid><bndbox><xmax>60</xmax><xmin>20</xmin><ymax>90</ymax>" \
                       "<ymin>30</ymin></bndbox></object>"
        xml = vid / "Annotations" / "VID" / "train" / video / f"{k:06d}.xml"
        xml.parent.mkdir(parents=True, exist_ok=True)
        xml.write_text(f"<annotation><filename>{k:06d}</filename>{objects}</annotation>")
    out = tmp_path / "vid_cache"
    assert prepare("vid", vid, out, workers=1, progress=False).written == 3
    meta = json.loads((out / "train.json").read_text())
    assert set(meta[video]) == {"00", "03"} and set(meta[video]["00"]) == {"000000", "000001"}
    assert (out / "crop511" / video / "000000.03.x.jpg").is_file()
    check_cache(out, 2)


def test_ytbb(tmp_path):
    # YouTube-BB: normalised boxes in the csv, one image per (frame, object)
    x, y, w, h = BOX
    ytbb = tmp_path / "ytbb"
    rows = []
    for k, timestamp in enumerate((1000, 2000, 3000)):
        frame(ytbb / "yt_bb_detection_train" / "5" / f"abcdefghijk_{timestamp}_5_0.jpg", seed=k)
        presence = "absent" if timestamp == 2000 else "present"
        rows.append(f"abcdefghijk,{timestamp},5,cat,0,{presence},{x / 300},{(x + w) / 300},{y / 200},{(y + h) / 200}")
    (ytbb / "yt_bb_detection_train.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "ytbb_cache"
    assert prepare("ytbb", ytbb, out, workers=1, progress=False).written == 2
    meta = json.loads((out / "train.json").read_text())
    boxes = meta["yt_bb_detection_train/5/abcdefghijk"]["00"]
    assert set(boxes) == {"000001", "000003"}
    np.testing.assert_allclose(boxes["000003"], [x, y, x + w, y + h], atol=1e-6)
    check_cache(out, 1)


def test_cli_prepare_with_workers(tmp_path, capsys):
    root = tmp_path / "seqs"
    (root).mkdir()
    names = [f"GOT-10k_Train_{k:06d}" for k in range(1, 4)]
    (root / "list.txt").write_text("\n".join(names))
    for n, name in enumerate(names):
        for k in range(1, 3):
            frame(root / name / f"{k:08d}.jpg", seed=10 * n + k)
        (root / name / "groundtruth.txt").write_text(f"{','.join(map(str, BOX))}\n" * 2)
    out = tmp_path / "cache"
    code = main(["prepare", "got10k", "--root", str(root), "--out", str(out), "--workers", "2", "--no-progress"])
    assert code == 0
    assert "3 videos, 6 crops written" in capsys.readouterr().out
    check_cache(out, 3)
    assert main(["prepare", "lasot", "--root", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "no such dataset folder" in capsys.readouterr().err


def test_list_jobs_rejects_unknown_layouts(tmp_path):
    from hift.errors import InputError

    with pytest.raises(InputError, match="ILSVRC2015"):
        list_jobs("vid", tmp_path)
    with pytest.raises(InputError, match="instances_train2017.json"):
        list_jobs("coco", tmp_path)
