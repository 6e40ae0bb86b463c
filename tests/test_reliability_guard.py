"""The output guard (``hift.io.guard``): no command writes over its own inputs or into an input
folder, ``--name`` stays inside ``--results``, a dangling or looping link is never followed, and
outputs are checked before any work (issue 29, defects 1, 2, 3 and 7)."""

from __future__ import annotations

import os

import pytest

from hift.errors import InputError
from hift.io.guard import check_name, guard
from test_reliability_eval import cli, make_benchmark


def _one_error_line(lines, *words):
    assert len(lines) == 1 and lines[0].startswith("hift: error: "), lines
    for word in words:
        assert word in lines[0], lines
    return lines[0]


@pytest.fixture
def frames(tmp_path):
    root = tmp_path / "bench"
    gts = make_benchmark(root, n_sequences=1, n_frames=6)
    return root, root / "seq0" / "img", gts


def test_track_refuses_to_write_its_boxes_over_an_input_frame(frames, random_checkpoint, capsys):
    _, img, _ = frames
    frame = sorted(img.iterdir())[4]
    before = frame.read_bytes()
    code, out, lines = cli(capsys, "track", img, "--init", "10,10,12,12", "--weights", random_checkpoint,
                           "--boxes", frame)
    assert code == 2 and out == ""
    _one_error_line(lines, "--boxes", "is a file of the input SOURCE")
    assert frame.read_bytes() == before
    new_frame = img / "9999.png"  # a new image there would be read as a frame next time
    code, _, lines = cli(capsys, "track", img, "--init", "10,10,12,12", "--weights", random_checkpoint,
                         "--save-video", new_frame)
    assert code == 2 and not new_frame.exists()
    _one_error_line(lines, "--save-video", "would be read as part of the input SOURCE")


def test_track_refuses_to_write_over_its_weights_even_through_a_link(frames, random_checkpoint, tmp_path, capsys):
    _, img, _ = frames
    weights = tmp_path / "w.pt"
    weights.write_bytes(random_checkpoint.read_bytes())
    link = tmp_path / "boxes.txt"
    link.symlink_to(weights)
    hard = tmp_path / "hard.txt"
    os.link(weights, hard)
    for out in (weights, link, hard):
        code, _, lines = cli(capsys, "track", img, "--init", "10,10,12,12", "--weights", weights, "--boxes", out)
        assert code == 2
        _one_error_line(lines, "is the input --weights")
    assert weights.read_bytes() == random_checkpoint.read_bytes()


def test_eval_refuses_to_write_its_json_over_an_annotation(frames, tmp_path, capsys):
    root, _, gts = frames
    assert cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf", "--results",
               tmp_path / "res", "--quiet")[0] == 0
    annotation = root / "seq0" / "groundtruth_rect.txt"
    if not annotation.exists():
        annotation = next(p for p in (root / "seq0").iterdir() if p.suffix == ".txt")
    before = annotation.read_text()
    code, out, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", tmp_path / "res",
                           "--json", annotation)
    assert code == 2 and out == ""
    _one_error_line(lines, "--json", "inside the input --root")
    assert annotation.read_text() == before
    result = tmp_path / "res" / "folder" / "kcf" / "seq0.txt"  # a result being scored is an input too
    kept = result.read_text()
    code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", tmp_path / "res",
                         "--markdown", result)
    assert code == 2 and result.read_text() == kept
    _one_error_line(lines, "--markdown", "inside the input results folder")
    scores = tmp_path / "res" / "scores.json"  # beside the tracker folders is fine
    assert cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", tmp_path / "res",
               "--json", scores)[0] == 0 and scores.is_file()


@pytest.mark.parametrize("name", ["../../escaped", "/abs/path", "<script>alert(1)</script>", "..", "", "a\nb",
                                  "nul\x00byte"])
def test_test_name_must_be_one_folder_name(frames, tmp_path, capsys, name):
    root, _, _ = frames
    results = tmp_path / "deep" / "res"
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    code, out, lines = cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf",
                           "--results", results, "--name", name, "--quiet")
    assert code == 2 and out == ""
    _one_error_line(lines, "--name", "single folder name")
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # nothing written anywhere


def test_test_results_may_not_lie_inside_the_dataset(frames, capsys):
    root, _, _ = frames
    code, _, lines = cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf",
                         "--results", root / "seq0", "--quiet")
    assert code == 2
    _one_error_line(lines, "inside the input --root")
    assert not (root / "seq0" / "folder").exists()


def test_a_dangling_link_as_output_is_refused_and_creates_nothing(frames, random_checkpoint, tmp_path, capsys):
    _, img, _ = frames
    nowhere = tmp_path / "nonexistent" / "deeper" / "x.txt"
    dangling = tmp_path / "dangling.txt"
    dangling.symlink_to(nowhere)
    code, _, lines = cli(capsys, "track", img, "--init", "10,10,12,12", "--weights", random_checkpoint,
                         "--boxes", dangling)
    assert code == 2
    _one_error_line(lines, "does not exist", "does not follow it")
    assert not (tmp_path / "nonexistent").exists() and dangling.is_symlink()
    folder_link = tmp_path / "gone"  # a dangling link as a folder above the output
    folder_link.symlink_to(tmp_path / "nonexistent")
    code, _, lines = cli(capsys, "track", img, "--init", "10,10,12,12", "--weights", random_checkpoint,
                         "--boxes", folder_link / "boxes.txt")
    assert code == 2 and not (tmp_path / "nonexistent").exists()


def test_a_looping_link_as_output_is_refused_and_kept(frames, random_checkpoint, tmp_path, capsys):
    _, img, _ = frames
    loop = tmp_path / "loop.txt"
    loop.symlink_to(loop)
    code, _, lines = cli(capsys, "track", img, "--init", "10,10,12,12", "--weights", random_checkpoint,
                         "--boxes", loop)
    assert code == 2
    _one_error_line(lines, "--boxes", "is a symbolic link that loops")
    assert loop.is_symlink() and os.readlink(loop) == str(loop)


def test_atomic_writes_never_follow_a_dangling_link(tmp_path):
    from hift.io.atomic import write_text_atomic

    dangling = tmp_path / "d.txt"
    dangling.symlink_to(tmp_path / "missing" / "x.txt")
    with pytest.raises(InputError, match="does not exist"):
        write_text_atomic(dangling, "x")
    assert not (tmp_path / "missing").exists()


def test_bench_json_onto_a_folder_fails_before_benchmarking(tmp_path, capsys):
    # the weights do not exist: a guard that ran after loading them would name them instead
    code, out, lines = cli(capsys, "bench", "--weights", tmp_path / "missing.pt", "--json", tmp_path)
    assert code == 2 and out == ""
    _one_error_line(lines, "--json", "is a folder")


def test_export_onnx_onto_an_existing_file_fails_before_loading_the_model(tmp_path, capsys):
    existing = tmp_path / "model.onnx"
    existing.write_text("keep me")
    code, out, lines = cli(capsys, "export", existing, "--weights", tmp_path / "missing.pt")
    assert code == 2 and out == ""
    _one_error_line(lines, "OUT", "not a folder")
    assert existing.read_text() == "keep me"


def test_export_checkpoint_onto_its_own_weights_is_refused(random_checkpoint, tmp_path, capsys):
    weights = tmp_path / "w.pt"
    weights.write_bytes(random_checkpoint.read_bytes())
    code, _, lines = cli(capsys, "export", "--format", "checkpoint", weights, "--weights", weights)
    assert code == 2
    _one_error_line(lines, "is the input --weights")
    assert weights.read_bytes() == random_checkpoint.read_bytes()


def test_train_out_onto_an_existing_file_is_one_line(tmp_path, capsys):
    existing = tmp_path / "file"
    existing.write_text("x")
    code, _, lines = cli(capsys, "train", "--config", "cpu_smoke", "--out", existing, "--dry-run")
    assert code == 2
    _one_error_line(lines, "--out", "not a folder")


def test_prepare_out_inside_root_is_refused(tmp_path, capsys):
    (tmp_path / "raw").mkdir()
    code, _, lines = cli(capsys, "prepare", "got10k", "--root", tmp_path / "raw", "--out", tmp_path / "raw" / "out")
    assert code == 2
    _one_error_line(lines, "inside the input --root")


def test_eval_tracker_names_are_folder_names(frames, tmp_path, capsys):
    root, _, _ = frames
    code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", tmp_path,
                         "--tracker", "../kcf")
    assert code == 2
    _one_error_line(lines, "--tracker", "single folder name")


def test_eval_refuses_a_tracker_folder_named_with_a_terminal_escape(frames, tmp_path, capsys):
    import shutil

    root, _, _ = frames
    results = tmp_path / "res"
    assert cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf", "--results", results,
               "--quiet")[0] == 0
    shutil.copytree(results / "folder" / "kcf", results / "folder" / "esc\x1b[2Jred")  # would clear the terminal
    code, out, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results)
    assert code == 2 and "\x1b" not in out + "".join(lines)
    _one_error_line(lines, "tracker folder", "contains a control character")


def test_two_outputs_of_one_command_may_not_be_one_file(frames, random_checkpoint, tmp_path, capsys):
    root, img, _ = frames
    video = tmp_path / "v.mp4"
    video.write_bytes(b"an older video")
    link = tmp_path / "link.mp4"
    link.symlink_to(video)
    for boxes in (video, link):  # the boxes would replace the video, both reported written
        code, out, lines = cli(capsys, "track", img, "--init", "10,10,12,12", "--weights", random_checkpoint,
                               "--boxes", boxes, "--save-video", video)
        assert code == 2 and out == "" and video.read_bytes() == b"an older video"
        _one_error_line(lines, "--save-video", "is also --boxes", "its own path")
    assert cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf", "--results",
               tmp_path / "res", "--quiet")[0] == 0
    report = tmp_path / "r.txt"
    code, out, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", tmp_path / "res",
                           "--json", report, "--markdown", report)
    assert code == 2 and out == "" and not report.exists()
    _one_error_line(lines, "--markdown", "is also --json")


def test_guard_and_names_directly(tmp_path):
    assert check_name("kcf run-2.1") == "kcf run-2.1"
    for bad in ("a/b", "a\\b", ".", "..", " ", "x\x07", "é" * 200):
        with pytest.raises(InputError):
            check_name(bad)
    data = tmp_path / "data"
    data.mkdir()
    (data / "f.jpg").write_bytes(b"x")
    guard(files=[("--out", tmp_path / "out.txt")], inputs=[("SOURCE", data / "f.jpg")], input_folders=[("DATA", data)])
    with pytest.raises(InputError, match="inside the input DATA"):
        guard(folders=[("--out", data)], input_folders=[("DATA", data)])
    with pytest.raises(InputError, match="is the input SOURCE"):
        guard(files=[("--out", data / ".." / "data" / "f.jpg")], inputs=[("SOURCE", data / "f.jpg")])


def test_train_overwrite_may_not_remove_its_own_config(tmp_path, capsys):
    from hift.cli.train_cmd import RUN_FILES
    from hift.io.guard import TRAIN_RUN_FILES

    assert tuple(RUN_FILES) == TRAIN_RUN_FILES  # the guard knows what --overwrite removes
    run = tmp_path / "run"
    run.mkdir()
    config = run / "config.yaml"
    config.write_text("extends: cpu_smoke\n")
    code, _, lines = cli(capsys, "train", "--config", config, "--out", run, "--overwrite", "--dry-run")
    assert code == 2
    _one_error_line(lines, "--overwrite would remove the input --config")
    assert config.read_text() == "extends: cpu_smoke\n"
