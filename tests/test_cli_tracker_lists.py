"""``--tracker A,B`` in ``hift test`` (each tracker into its own folder, as separate runs would
write it; ``--name`` the prefix) and ``hift bench`` (timed in one run, with ``--param``), on the
first frames of the shared DTB70 sequences."""

from __future__ import annotations

import json
import shutil

import pytest

from conftest import shared_path
from hift.cli.main import main

SEQUENCES = ("Gull2", "Surfing06")


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    """A ``folder`` benchmark of the first 6 frames of two shared DTB70 sequences."""
    source = shared_path("data", "benchmarks", "DTB70")
    root = tmp_path_factory.mktemp("mini")
    for name in SEQUENCES:
        (root / name / "img").mkdir(parents=True)
        for image in sorted((source / name / "img").iterdir())[:6]:
            shutil.copy(image, root / name / "img" / image.name)
        lines = (source / name / "groundtruth_rect.txt").read_text().splitlines()[:6]
        (root / name / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return root


def _test(root, results, *extra):
    return main(["test", "--dataset", "folder", "--root", str(root), "--results", str(results), "--quiet",
                 "--threads", "1", *map(str, extra)])


def _boxes(folder):
    return {name: (folder / f"{name}.txt").read_bytes() for name in SEQUENCES}


def _record(folder):
    stored = json.loads((folder / ".hift_run.json").read_text())
    return stored["records"][stored["current"]]


def test_a_list_runs_each_tracker_into_its_own_prefixed_folder(mini, tmp_path, capsys):
    assert _test(mini, tmp_path / "list", "--tracker", "kcf,csrt", "--name", "exp") == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(" on ")[0] for line in lines] == ["hift test: exp-kcf", "hift test: exp-csrt"]
    listed = tmp_path / "list" / "folder"
    assert sorted(p.name for p in listed.iterdir()) == ["exp-csrt", "exp-kcf"]
    for tracker in ("kcf", "csrt"):
        assert _test(mini, tmp_path / "alone", "--tracker", tracker) == 0
        alone = tmp_path / "alone" / "folder" / tracker
        assert _boxes(listed / f"exp-{tracker}") == _boxes(alone)  # what a separate run writes
        assert _record(listed / f"exp-{tracker}") == _record(alone) == {"tracker": tracker}


def test_weights_and_param_go_to_hift_in_a_list(mini, random_checkpoint, tmp_path, capsys):
    hift_options = ["--weights", random_checkpoint, "--param", "window_influence=0.3", "--backend", "eager",
                    "--device", "cpu"]
    assert _test(mini, tmp_path / "list", "--tracker", "hift,kcf", *hift_options) == 0
    assert _test(mini, tmp_path / "alone", "--tracker", "hift", *hift_options) == 0
    listed, alone = tmp_path / "list" / "folder", tmp_path / "alone" / "folder"
    assert _boxes(listed / "hift") == _boxes(alone / "hift")
    record = _record(listed / "hift")
    assert record == _record(alone / "hift") and record["param"] == {"window_influence": "0.3"}
    assert _record(listed / "kcf") == {"tracker": "kcf"}
    capsys.readouterr()


@pytest.mark.parametrize("extra, needle", [
    (["--tracker", "kcf,kcf"], "kcf is named twice"),
    (["--tracker", "kcf,csrt", "--param", "lr=0.2"], "--param is for --tracker hift, not kcf,csrt"),
    (["--tracker", "csrt,nano", "--nano-dir", "EMPTY"], "nano: no ONNX file"),
    (["--tracker", "kcf,csrt", "--name", "a/b"], "--name 'a/b'"),
])
def test_a_bad_list_is_one_line_before_any_tracker_runs(mini, tmp_path, capsys, extra, needle):
    (tmp_path / "empty").mkdir()
    extra = [str(tmp_path / "empty") if value == "EMPTY" else value for value in extra]
    assert _test(mini, tmp_path / "res", *extra) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("hift: error:")]
    assert len(errors) == 1 and needle in errors[0], errors
    assert not (tmp_path / "res" / "folder").exists() or not any((tmp_path / "res" / "folder").iterdir())


def test_bench_times_a_tracker_list_in_one_run_with_param(random_checkpoint, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--weights", str(random_checkpoint), "--backend", "eager", "--frames", "2", "--repeats",
                 "2", "--threads", "1", "--quiet", "--tracker", "hift,kcf,csrt", "--param", "window_influence=0.3",
                 "--json", str(out)]) == 0
    report = capsys.readouterr().out
    result = json.loads(out.read_text())
    assert [peer["name"].split(":")[0] for peer in result["peers"]] == ["kcf", "csrt"]
    assert result["peer"] == result["peers"][0]
    for peer in result["peers"]:
        assert len(peer["fps_runs"]) == 2 and peer["ratio"] == pytest.approx(result["fps"] / peer["fps"]["median"])
        assert f"peer {peer['name']}: " in report
    assert result["param"] == {"window_influence": 0.3} and result["tracker_params"]["window_influence"] == 0.3
    assert "with --param window_influence=0.3" in report
    assert main(["bench", "--weights", str(random_checkpoint), "--param", "window_influence=7"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("hift: error:")]
    assert len(errors) == 1 and "--param" in errors[0] and "window_influence" in errors[0], errors


def test_a_list_under_the_vot_protocol_writes_each_trackers_trajectories(mini, tmp_path, capsys):
    assert _test(mini, tmp_path / "list", "--protocol", "vot", "--tracker", "kcf,csrt") == 0
    assert _test(mini, tmp_path / "alone", "--protocol", "vot", "--tracker", "csrt") == 0
    assert len(capsys.readouterr().out.splitlines()) == 3
    for name in SEQUENCES:
        trajectory = f"baseline/{name}/{name}_001.txt"
        assert (tmp_path / "list" / "folder" / "kcf" / trajectory).is_file()
        listed = (tmp_path / "list" / "folder" / "csrt" / trajectory).read_bytes()
        assert listed == (tmp_path / "alone" / "folder" / "csrt" / trajectory).read_bytes()
