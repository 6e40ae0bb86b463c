"""Audit of the benchmark readers: names that are no sequence of the benchmark, names in another
case, ``--sequences`` mistakes, skipped folders and the order of frames."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path
from hift.errors import InputError
from hift.evaluation.benchmarks import load_benchmark, load_table, parse_sequence_list
from hift.evaluation.report import evaluate
from hift.evaluation.results import ResultWarning


def gt_lines(n, start=10.0):
    return "".join(f"{start + i},{20 + i},30,40\n" for i in range(n))


def dtb70_sequence(root: Path, name: str, n: int = 3, frame_names=None) -> None:
    (root / name / "img").mkdir(parents=True)
    for frame in frame_names or [f"{i:05d}.jpg" for i in range(1, n + 1)]:
        (root / name / "img" / frame).write_bytes(b"")
    (root / name / "groundtruth_rect.txt").write_text(gt_lines(n))


def messages(caught):
    return [str(w.message) for w in caught if issubclass(w.category, ResultWarning)]


def test_dtb70_folder_that_is_no_dtb70_sequence_is_left_out_with_a_warning(tmp_path):
    for name in ("Gull2", "BMX2", "MyClip"):
        dtb70_sequence(tmp_path, name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        benchmark = load_benchmark("DTB70", tmp_path)
    assert benchmark.names == ["BMX2", "Gull2"]  # MyClip is not scored into the DTB70 mean
    assert any("MyClip" in m and "left out" in m for m in messages(caught))


def test_names_in_another_case_take_the_benchmarks_spelling(tmp_path):
    dtb70_sequence(tmp_path / "dtb", "gull2")
    benchmark = load_benchmark("DTB70", tmp_path / "dtb", sequences="Gull2")
    gull2 = benchmark["Gull2"]
    assert gull2.attributes == tuple(load_table("DTB70_attributes.json")["Gull2"])
    assert gull2.frame_paths[0].parent.parent.name == "gull2" and len(gull2.frame_paths) == 3
    entry = load_table("UAV123_10fps_frames.json")["bike1"]
    (tmp_path / "uav").mkdir()
    (tmp_path / "uav" / "Bike1.txt").write_text(gt_lines(entry["end_frame"] - entry["start_frame"] + 1))
    uav = load_benchmark("UAV123_10fps", tmp_path / "uav", sequences="bike1", frames=False)
    assert uav.names == ["bike1"] and "SV" in uav["bike1"].attributes


def test_two_files_for_one_sequence_are_an_error(tmp_path):
    dtb70_sequence(tmp_path, "Gull2")
    dtb70_sequence(tmp_path, "gull2")
    with pytest.raises(InputError, match="'Gull2' and 'gull2', both sequence Gull2"):
        load_benchmark("DTB70", tmp_path, sequences="Gull2")


def test_sequences_option_case_repeats_suggestions_and_empty(tmp_path):
    for name in ("Gull1", "Gull2"):
        dtb70_sequence(tmp_path, name)
    assert load_benchmark("DTB70", tmp_path, sequences="gull2").names == ["Gull2"]
    assert load_benchmark("DTB70", tmp_path, sequences=["Gull2,Gull1", "Gull2"]).names == ["Gull2", "Gull1"]
    with pytest.raises(InputError, match=r"no sequence 'Gul2' in this benchmark \(did you mean Gull2"):
        load_benchmark("DTB70", tmp_path, sequences="Gul2")
    for empty in ("", [""], [" , "]):  # an empty shell variable would otherwise run all sequences
        with pytest.raises(InputError, match="--sequences names no sequence"):
            parse_sequence_list(empty)
    assert parse_sequence_list(None) is None


def test_folder_without_ground_truth_is_not_skipped_silently(tmp_path):
    (tmp_path / "a" / "img").mkdir(parents=True)
    (tmp_path / "a" / "img" / "0001.jpg").write_bytes(b"")
    (tmp_path / "a" / "groundtruth.txt").write_text(gt_lines(1))
    (tmp_path / "b" / "img").mkdir(parents=True)
    (tmp_path / "b" / "gt.txt").write_text(gt_lines(1))
    with pytest.warns(ResultWarning, match="without groundtruth.txt or groundtruth_rect.txt, left out: b"):
        assert load_benchmark("folder", tmp_path).names == ["a"]


def test_frames_in_numeric_order_and_hidden_files_skipped(tmp_path):
    (tmp_path / "clip" / "img").mkdir(parents=True)
    for i in range(1, 13):  # unpadded names: 10.jpg must not come right after 1.jpg
        (tmp_path / "clip" / "img" / f"{i}.jpg").write_bytes(b"")
    (tmp_path / "clip" / "groundtruth.txt").write_text(gt_lines(12))
    paths = load_benchmark("folder", tmp_path)["clip"].frame_paths
    assert [p.name for p in paths] == [f"{i}.jpg" for i in range(1, 13)]
    names = [f"{i:05d}.jpg" for i in range(1, 4)] + [f"._{i:05d}.jpg" for i in range(1, 4)]  # macOS copies
    dtb70_sequence(tmp_path / "dtb", "Gull2", 3, names)
    paths = load_benchmark("DTB70", tmp_path / "dtb", sequences="Gull2")["Gull2"].frame_paths
    assert [p.name for p in paths] == ["00001.jpg", "00002.jpg", "00003.jpg"]


def test_shared_dtb70_in_lower_case_scores_as_the_original(tmp_path):
    """The shared DTB70 sequences under lower-case folder names read with their DTB70 names and
    attributes, and the published trackers' results score the same as on the original folders."""
    source = shared_path("data", "benchmarks", "DTB70")
    results = shared_path("data", "benchmarks", "results")
    names = ["Gull2", "MountainBike6", "Surfing06"]
    for name in names:
        (tmp_path / name.lower()).symlink_to(source / name, target_is_directory=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResultWarning)
        lower = load_benchmark("DTB70", tmp_path)
        original = load_benchmark("DTB70", source)
    assert lower.names == original.names == names
    assert [s.attributes for s in lower] == [s.attributes for s in original] != [(), (), ()]
    assert [len(s.frame_paths) for s in lower] == [237, 81, 106]
    ours, theirs = evaluate(lower, results, ["SiamAPN++"]), evaluate(original, results, ["SiamAPN++"])
    assert ours.trackers["SiamAPN++"].overall.success_auc == theirs.trackers["SiamAPN++"].overall.success_auc
    assert np.isfinite(ours.trackers["SiamAPN++"].overall.success_auc)


def test_result_files_match_sequences_ignoring_case_and_strays_are_named(tmp_path, capsys):
    """Results written as ``SEQ0.txt`` score as seq0's; a file of no sequence of a complete
    benchmark is named in a warning (results of another dataset are not scored silently); two
    spellings of one sequence's result are an error."""
    from test_reliability_eval import cli, make_benchmark, write_gt

    gts = make_benchmark(tmp_path / "bench")
    exact, other = tmp_path / "res" / "folder" / "exact", tmp_path / "res" / "folder" / "other"
    for folder, names in ((exact, ["seq0", "seq1"]), (other, ["SEQ0", "seq1", "Gull2"])):
        folder.mkdir(parents=True)
        for name in names:
            write_gt(folder / f"{name}.txt", gts.get(name.lower(), gts["seq0"]) + 1.0)
    code, out, lines = cli(capsys, "eval", "--dataset", "folder", "--root", tmp_path / "bench",
                           "--results", tmp_path / "res", "--json", tmp_path / "scores.json")
    assert code == 0, lines
    assert any("1 result file(s) of no folder sequence, not scored: Gull2.txt" in line for line in lines), lines
    import json

    trackers = json.loads((tmp_path / "scores.json").read_text())["trackers"]
    for key in ("success_auc", "precision_20", "sequences"):
        assert trackers["other"][key] == trackers["exact"][key], key  # SEQ0.txt scored as seq0's result
    write_gt(other / "seq0.txt", gts["seq0"])
    code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--root", tmp_path / "bench",
                         "--results", tmp_path / "res")
    assert code == 2 and any("SEQ0.txt and seq0.txt" in line and "results of one sequence" in line
                             for line in lines), lines
