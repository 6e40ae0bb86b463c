"""Benchmark readers on tiny fabricated layouts, and the shipped tables against the annotation files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path
from hift.errors import InputError
from hift.evaluation.benchmarks import DATASETS, canonical_name, load_benchmark, load_table
from hift.evaluation.results import ResultWarning


def gt_lines(n, start=10.0):
    return "".join(f"{start + i},{20 + i},30,40\n" for i in range(n))


def touch_frames(folder: Path, names):
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        (folder / name).write_bytes(b"")   # readers list frames; they do not decode them


def frame_range(entry):
    return range(entry["start_frame"], entry["end_frame"] + 1)


def length(entry):
    return entry["end_frame"] - entry["start_frame"] + 1


# --- UAV123 family ---------------------------------------------------------------------------------

def test_uav123_official_layout_with_a_frame_range(tmp_path):
    table = load_table("UAV123_frames.json")
    for seq in ("uav6", "bird1_2"):
        entry = table[seq]
        (tmp_path / "anno" / "UAV123").mkdir(parents=True, exist_ok=True)
        (tmp_path / "anno" / "UAV123" / f"{seq}.txt").write_text(gt_lines(length(entry)))
        touch_frames(tmp_path / "data_seq" / "UAV123" / entry["folder"], [f"{i:06d}.jpg" for i in frame_range(entry)])
    with pytest.warns(ResultWarning, match="holds 2 of 123"):
        benchmark = load_benchmark("UAV123", tmp_path)
    assert benchmark.layout == "official" and not benchmark.complete
    bird = benchmark["bird1_2"]
    assert bird.frame_paths[0].name == "000775.jpg" and bird.frame_paths[-1].name == "001477.jpg"
    assert bird.frame_paths[0].parent.name == "bird1" and len(bird.frame_paths) == len(bird) == 703
    assert "OV" in bird.attributes and benchmark.attribute_names["OV"] == "Out-of-View"
    # --sequences: a partial root is fine and not warned about
    only = load_benchmark("UAV123", tmp_path, sequences="uav6")
    assert only.names == ["uav6"]
    with pytest.raises(InputError, match="no sequence 'nope'"):
        load_benchmark("UAV123", tmp_path, sequences=["nope"])
    with pytest.raises(InputError, match="car2.*not found"):
        load_benchmark("UAV123", tmp_path, sequences="uav6,car2")


def test_uav123_10fps_hift_flattened_layout(tmp_path):
    table = load_table("UAV123_10fps_frames.json")
    for seq in ("uav2", "person8_2"):
        n = length(table[seq])
        (tmp_path / "anno").mkdir(exist_ok=True)
        (tmp_path / "anno" / f"{seq}.txt").write_text(gt_lines(n))
        touch_frames(tmp_path / "data_seq" / seq, [f"{i:06d}.jpg" for i in range(1, n + 3)])  # extra frames ignored
    benchmark = load_benchmark("UAV123@10fps", tmp_path, sequences="uav2,person8_2")
    assert benchmark.name == "UAV123_10fps" and benchmark.layout == "flattened"
    assert [len(s.frame_paths) for s in benchmark] == [length(table["uav2"]), length(table["person8_2"])]
    assert benchmark["uav2"].frame_paths[0].parent.name == "uav2"


def test_uav20l_frames_come_from_uav123_folders(tmp_path):
    entry = load_table("UAV20L_frames.json")["car3"]
    (tmp_path / "anno" / "UAV20L").mkdir(parents=True)
    (tmp_path / "anno" / "UAV20L" / "car3.txt").write_text(gt_lines(length(entry)))
    touch_frames(tmp_path / "data_seq" / "UAV123" / "car3", [f"{i:06d}.jpg" for i in frame_range(entry)])
    benchmark = load_benchmark("UAV20L", tmp_path, sequences="car3")
    assert len(benchmark["car3"].frame_paths) == 1717 and benchmark["car3"].attributes == ()


def test_uav_wrong_length_and_missing_frames(tmp_path):
    (tmp_path / "anno").mkdir()
    (tmp_path / "anno" / "uav6.txt").write_text(gt_lines(5))
    with pytest.raises(InputError, match="uav6.txt: 5 boxes, but UAV123 sequence uav6 has 109 frames"):
        load_benchmark("UAV123", tmp_path, sequences="uav6")
    (tmp_path / "anno" / "uav6.txt").write_text(gt_lines(109))
    with pytest.raises(InputError, match="no frame folder"):
        load_benchmark("UAV123", tmp_path, sequences="uav6")
    assert len(load_benchmark("UAV123", tmp_path, sequences="uav6", frames=False)["uav6"]) == 109


def test_no_layout_says_what_was_expected_where(tmp_path):
    with pytest.raises(InputError) as error:
        load_benchmark("UAV123", tmp_path)
    message = str(error.value)
    assert "anno/UAV123/<seq>.txt" in message and "anno/<seq>.txt" in message and str(tmp_path) in message
    with pytest.raises(InputError, match="groundtruth_rect.txt"):
        load_benchmark("DTB70", tmp_path)
    with pytest.raises(InputError, match="no such folder"):
        load_benchmark("DTB70", tmp_path / "missing")
    with pytest.raises(InputError, match="unknown dataset"):
        canonical_name("VOT2018")


# --- other benchmarks ----------------------------------------------------------------------------

def test_dtb70_official_and_annotation_only(tmp_path):
    for seq, n in (("Gull2", 4), ("BMX2", 3)):
        touch_frames(tmp_path / "full" / seq / "img", [f"{i:05d}.jpg" for i in range(1, n + 1)])
        (tmp_path / "full" / seq / "groundtruth_rect.txt").write_text(gt_lines(n))
        (tmp_path / "anno").mkdir(exist_ok=True)
        (tmp_path / "anno" / f"{seq}.txt").write_text(gt_lines(n))
    with pytest.warns(ResultWarning):
        full = load_benchmark("DTB70", tmp_path / "full")
    assert full.names == ["BMX2", "Gull2"] and len(full["Gull2"].frame_paths) == 4
    assert full["Gull2"].attributes == tuple(load_table("DTB70_attributes.json")["Gull2"])
    annotations = load_benchmark("DTB70", tmp_path / "anno", sequences="Gull2,BMX2", frames=False)
    assert np.array_equal(annotations["Gull2"].ground_truth, full["Gull2"].ground_truth)
    with pytest.raises(InputError, match="holds only annotations"):
        load_benchmark("DTB70", tmp_path / "anno", sequences="Gull2")


def test_uavdt_and_visdrone(tmp_path):
    touch_frames(tmp_path / "uavdt" / "data_seq" / "S0101", [f"img{i:06d}.jpg" for i in range(1, 4)])
    (tmp_path / "uavdt" / "anno").mkdir(parents=True)
    (tmp_path / "uavdt" / "anno" / "S0101_gt.txt").write_text(gt_lines(3))
    uavdt = load_benchmark("UAVDT", tmp_path / "uavdt")
    assert uavdt.names == ["S0101"] and uavdt["S0101"].frame_paths[-1].name == "img000003.jpg"
    touch_frames(tmp_path / "vis" / "sequences" / "uav0000001_00000_s", [f"img{i:07d}.jpg" for i in range(1, 3)])
    (tmp_path / "vis" / "annotations").mkdir(parents=True)
    (tmp_path / "vis" / "annotations" / "uav0000001_00000_s.txt").write_text(gt_lines(2))
    vis = load_benchmark("VisDrone", tmp_path / "vis")
    assert len(vis["uav0000001_00000_s"].frame_paths) == 2


def test_otb100_split_targets_and_frame_ranges(tmp_path):
    touch_frames(tmp_path / "Jogging" / "img", [f"{i:04d}.jpg" for i in range(1, 4)])
    (tmp_path / "Jogging" / "groundtruth_rect.1.txt").write_text(gt_lines(3).replace(",", "\t"))
    (tmp_path / "Jogging" / "groundtruth_rect.2.txt").write_text(gt_lines(3).replace(",", " "))
    touch_frames(tmp_path / "Human4" / "img", [f"{i:04d}.jpg" for i in range(1, 3)])
    (tmp_path / "Human4" / "groundtruth_rect.1.txt").write_text("\n")
    (tmp_path / "Human4" / "groundtruth_rect.2.txt").write_text(gt_lines(2))
    touch_frames(tmp_path / "Football1" / "img", [f"{i:04d}.jpg" for i in range(1, 81)])
    (tmp_path / "Football1" / "groundtruth_rect.txt").write_text(gt_lines(74))
    otb = load_benchmark("OTB100", tmp_path)
    assert otb.names == ["Football1", "Human4-2", "Jogging-1", "Jogging-2"]
    assert len(otb["Football1"].frame_paths) == 74 and otb["Jogging-2"].ground_truth[0, 0] == 10


def test_got10k_val_absence_is_nan(tmp_path):
    seq = tmp_path / "val" / "GOT-10k_Val_000001"
    touch_frames(seq, [f"{i:08d}.jpg" for i in range(1, 4)])
    (seq / "groundtruth.txt").write_text(gt_lines(3))
    (seq / "absence.label").write_text("0\n1\n0\n")
    (tmp_path / "val" / "list.txt").write_text("GOT-10k_Val_000001\n")
    sequence = load_benchmark("GOT10k_val", tmp_path)["GOT-10k_Val_000001"]
    assert np.isnan(sequence.ground_truth[1]).all() and not np.isnan(sequence.ground_truth[0]).any()
    assert sequence.absent.tolist() == [False, True, False] and len(sequence.frame_paths) == 3


def test_lasot_test_split_and_flags(tmp_path):
    for name in ("airplane-1", "airplane-13"):
        seq = tmp_path / "airplane" / name
        touch_frames(seq / "img", [f"{i:08d}.jpg" for i in range(1, 5)])
        (seq / "groundtruth.txt").write_text(gt_lines(4))
        (seq / "full_occlusion.txt").write_text("0,0,1,0")
        (seq / "out_of_view.txt").write_text("0,0,0,1")
    (tmp_path / "testing_set.txt").write_text("airplane-1\nairplane-13\nbasketball-1\n")
    lasot = load_benchmark("LaSOT", tmp_path)
    assert lasot.names == ["airplane-1", "airplane-13"]
    assert lasot["airplane-1"].absent.tolist() == [False, False, True, True]
    assert np.isnan(lasot["airplane-1"].ground_truth[2:]).all()


def test_generic_folder(tmp_path):
    touch_frames(tmp_path / "a" / "img", ["1.png", "2.png"])
    (tmp_path / "a" / "groundtruth.txt").write_text(gt_lines(2))
    touch_frames(tmp_path / "b", ["f1.jpg", "f2.jpg", "f3.jpg"])
    (tmp_path / "b" / "groundtruth_rect.txt").write_text(gt_lines(3))
    folder = load_benchmark("folder", tmp_path)
    assert folder.names == ["a", "b"] and len(folder["b"].frame_paths) == 3
    (tmp_path / "b" / "groundtruth_rect.txt").write_text(gt_lines(4))
    with pytest.raises(InputError, match="holds 3 frames, the ground truth has 4"):
        load_benchmark("folder", tmp_path)


def test_every_dataset_name_has_a_reader():
    assert [canonical_name(d) for d in DATASETS] == list(DATASETS)


# --- shipped tables are the facts in shared ---------------------------------------------------------

def test_frame_tables_match_annotation_files():
    annotations = shared_path("data", "benchmarks", "annotations")
    tables = shared_path("data", "benchmarks", "sequence_tables")
    for dataset in ("UAV123", "UAV123_10fps", "UAV20L"):
        assert load_table(f"{dataset}_frames.json") == json.loads((tables / f"{dataset}.json").read_text())
    for dataset in ("UAV123_10fps", "UAV20L"):
        table = load_table(f"{dataset}_frames.json")
        files = sorted(p.stem for p in (annotations / dataset).glob("*.txt"))
        assert files == sorted(table)
        for name, entry in table.items():
            lines = (annotations / dataset / f"{name}.txt").read_text().split()
            assert len(lines) == length(entry), (dataset, name)
    uav123, uav10 = load_table("UAV123_frames.json"), load_table("UAV123_10fps_frames.json")
    assert set(uav123) == set(uav10) and all(uav123[k]["folder"] == uav10[k]["folder"] for k in uav123)
    assert sum(v["start_frame"] > 1 for v in uav123.values()) > 0
    assert sum(1 for v in uav123.values() if v["folder"] != next(k for k in uav123 if uav123[k] is v)) == 51


def test_attribute_tables_match_shared():
    attributes = shared_path("data", "benchmarks", "attributes")
    assert load_table("UAV123_attributes.json") == json.loads((attributes / "UAV123.json").read_text())
    assert load_table("UAV123_attribute_names.json") == json.loads((attributes / "UAV123_attribute_names.json").read_text())
    att = shared_path("data", "benchmarks", "annotations", "DTB70", "att")
    names = list(load_table("DTB70_attribute_names.json"))
    table = load_table("DTB70_attributes.json")
    assert len(names) == 11 and len(table) == 70
    for path in att.glob("*.txt"):
        flags = [int(v) for v in path.read_text().replace(",", " ").split()]
        assert list(table[path.stem]) == [n for n, f in zip(names, flags) if f], path.stem


def test_shared_dtb70_mini_reads_with_frames():
    root = shared_path("data", "benchmarks", "DTB70")
    benchmark = load_benchmark("DTB70", root, sequences="Gull2,MountainBike6,Surfing06")
    assert [len(s.frame_paths) for s in benchmark] == [237, 81, 106]
    assert all(len(s.frame_paths) == len(s) for s in benchmark)
