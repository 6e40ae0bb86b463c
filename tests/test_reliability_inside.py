"""No output lies inside an input folder, whatever its name and whether it exists yet: a frame
folder, a dataset root, an exported model, a peer's model folder, the results being scored, and
every data folder a training config names (issue 29, "nor lie inside an input dataset folder")."""

from __future__ import annotations

import pytest

from test_reliability_eval import cli, make_benchmark


def _one_error_line(lines, *words):
    assert len(lines) == 1 and lines[0].startswith("hift: error: "), lines
    for word in words:
        assert word in lines[0], lines
    return lines[0]


def _listing(folder):
    return sorted(p.relative_to(folder) for p in folder.rglob("*"))


@pytest.fixture
def bench(tmp_path):
    root = tmp_path / "bench"
    make_benchmark(root, n_sequences=1, n_frames=4)
    return root


@pytest.mark.parametrize("option, name", [("--boxes", "boxes.txt"), ("--boxes", "new/deeper/boxes.txt"),
                                          ("--save-video", "clip.mp4")])
def test_track_writes_nothing_into_its_frame_folder(bench, random_checkpoint, capsys, option, name):
    img = bench / "seq0" / "img"
    before = _listing(bench)
    code, out, lines = cli(capsys, "track", img, "--init", "10,10,12,12", "--weights", random_checkpoint,
                           option, img / name)
    assert code == 2 and out == ""
    _one_error_line(lines, option, "lies inside the input SOURCE", "write elsewhere")
    assert _listing(bench) == before  # no file, no folder made


def test_track_of_a_sequence_folder_keeps_its_annotation_folder_closed(bench, random_checkpoint, capsys):
    sequence = bench / "seq0"  # SOURCE a sequence folder: frames in img/, the annotation beside
    code, _, lines = cli(capsys, "track", sequence, "--init", "10,10,12,12", "--weights", random_checkpoint,
                         "--boxes", sequence / "boxes.txt")
    assert code == 2 and not (sequence / "boxes.txt").exists()
    _one_error_line(lines, "inside the input SOURCE")


def test_demo_out_inside_its_source_is_refused(bench, capsys):
    img = bench / "seq0" / "img"
    code, _, lines = cli(capsys, "demo", "--source", img, "--out", img / "demo")
    assert code == 2 and not (img / "demo").exists()
    _one_error_line(lines, "--out", "inside the input --source")


def test_export_into_the_exported_model_folder_it_reads_is_refused(tmp_path, capsys):
    exported = tmp_path / "exported"
    exported.mkdir()
    (exported / "hift.json").write_text("{}")
    before = _listing(exported)
    for argv in (["export", exported / "again"], ["export", "--format", "checkpoint", exported / "w.pt"]):
        code, _, lines = cli(capsys, *argv, "--weights", exported)
        assert code == 2
        _one_error_line(lines, "OUT", "inside the input --weights")
    assert _listing(exported) == before


def test_peer_folders_are_closed_to_results_and_reports(bench, tmp_path, capsys):
    peer = tmp_path / "nano3"
    peer.mkdir()
    code, _, lines = cli(capsys, "test", "--dataset", "folder", "--root", bench, "--tracker", "nano3",
                         "--nano3-dir", peer, "--results", peer / "res", "--quiet")
    assert code == 2
    _one_error_line(lines, "--results", "inside the input --nano3-dir")
    code, _, lines = cli(capsys, "bench", "--nano-dir", peer, "--json", peer / "bench.json")
    assert code == 2
    _one_error_line(lines, "--json", "inside the input --nano-dir")
    assert _listing(peer) == []


def test_eval_writes_nothing_among_the_tracker_folders_it_scores(bench, tmp_path, capsys):
    results = tmp_path / "res"
    assert cli(capsys, "test", "--dataset", "folder", "--root", bench, "--tracker", "kcf", "--results", results,
               "--quiet")[0] == 0
    for option, path in (("--plots", results / "folder" / "plots"), ("--json", results / "folder" / "s.json")):
        code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--root", bench, "--results", results,
                             option, path)
        assert code == 2 and not path.exists()  # a folder there would be scored as a tracker next time
        _one_error_line(lines, option, "inside the input results folder")


def _train_config(tmp_path, body: str):
    folder = tmp_path / "configs"
    folder.mkdir(exist_ok=True)
    config = folder / "run.yaml"
    config.write_text("extends: cpu_smoke\n" + body)
    return config


@pytest.mark.parametrize("where", ["data.sources.0.root", "validation.root", "annotation"])
def test_train_out_may_not_lie_inside_a_data_folder_of_its_config(bench, tmp_path, capsys, where):
    data = bench.parent / "photos"
    data.mkdir()
    (data / "boxes.json").write_text("[]")
    body = {"data.sources.0.root": "data:\n  sources:\n    - {kind: sequences, root: ../bench}\n",
            "validation.root": "validation:\n  root: ../bench\n",
            # images found beside their annotation: its folder is the dataset
            "annotation": "data:\n  sources:\n    - {kind: image_boxes, annotation: ../photos/boxes.json}\n"}[where]
    config = _train_config(tmp_path, body)  # relative paths: from the config file's folder
    inside = (data if where == "annotation" else bench) / "run"
    code, out, lines = cli(capsys, "train", "--config", config, "--out", inside, "--dry-run")
    assert code == 2 and out == "" and not inside.exists()
    label = "data.sources.0.annotation's folder" if where == "annotation" else where
    _one_error_line(lines, "--out", f"lies inside the input {label}")
    assert cli(capsys, "train", "--config", config, "--out", tmp_path / "run", "--dry-run")[0] == 0


def test_train_checks_the_out_dir_of_its_config_and_its_feature_cache(bench, tmp_path, capsys):
    config = _train_config(tmp_path, f"validation:\n  root: {bench}\nout_dir: {bench / 'seq0' / 'run'}\n")
    code, _, lines = cli(capsys, "train", "--config", config, "--dry-run")  # no --out: the config's out_dir
    assert code == 2
    _one_error_line(lines, "--out", "inside the input validation.root")
    cache = bench / "cache"
    code, _, lines = cli(capsys, "train", "--config", config, "--out", tmp_path / "run", "--dry-run",
                         "--set", f"feature_cache.dir={cache}")
    assert code == 2 and not cache.exists()
    _one_error_line(lines, "feature_cache.dir", "inside the input validation.root")


def test_train_resume_checks_the_data_folders_of_the_stored_config(bench, capsys):
    run = bench / "run"  # a run written inside its validation data
    run.mkdir()
    from hift.training.config import config_to_yaml, load_train_config

    (run / "config.yaml").write_text(config_to_yaml(load_train_config("cpu_smoke", [f"validation.root={bench}"])))
    code, _, lines = cli(capsys, "train", "--out", run, "--resume", "--dry-run")
    assert code == 2
    _one_error_line(lines, "--out", "inside the input validation.root")


def test_train_overwrite_may_not_remove_a_data_folder_inside_out(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "checkpoints" / "val").mkdir(parents=True)
    config = _train_config(tmp_path, f"validation:\n  root: {run / 'checkpoints' / 'val'}\n")
    code, _, lines = cli(capsys, "train", "--config", config, "--out", run, "--overwrite", "--dry-run")
    assert code == 2 and (run / "checkpoints" / "val").is_dir()
    _one_error_line(lines, "--overwrite would remove the input validation.root")
