"""Run records (``.hift_run.json``): written before the first sequence and as each one finishes, so
that a resume after kill -9 knows what made what is there; a resume or a shard into a folder of
another run is refused; ``hift eval`` refuses a folder that mixes runs (issue 29, defects 4 and 5)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest

from conftest import HeldRun
from hift.errors import InputError
from hift.io.run_records import RECORD_NAME, RunRecords, check_consistent, read_records
from test_reliability_eval import cli, make_benchmark

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def bench(tmp_path):
    root = tmp_path / "bench"
    return root, make_benchmark(root, n_sequences=3, n_frames=8)


def _test_args(root, results, tracker, *extra):
    return ["test", "--dataset", "folder", "--root", str(root), "--tracker", tracker, "--results", str(results),
            "--quiet", *map(str, extra)]


def _error(lines):
    errors = [line for line in lines if line.startswith("hift: error:")]
    assert len(errors) == 1 and len(lines) == 1, lines
    return errors[0]


def test_a_killed_run_has_its_record_and_resume_with_another_tracker_is_refused(bench, tmp_path, capsys):
    root, gts = bench
    results = tmp_path / "res"
    folder = results / "folder" / "kcf"
    env = {**os.environ, "PYTHONPATH": str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    held = HeldRun(tmp_path / "barrier", _test_args(root, results, "kcf"), after_replace="seq0.txt",
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    held.wait_held()
    held.process.send_signal(signal.SIGKILL)
    held.process.wait()
    records = read_records(folder)  # written before tracking began, not at the end
    assert records is not None and records["records"][records["current"]]["tracker"] == "kcf"
    code, _, lines = cli(capsys, *_test_args(root, results, "mosse", "--name", "kcf", "--resume"))
    assert code == 2
    line = _error(lines)
    assert "--resume" in line and "tracker 'kcf', this run 'mosse'" in line
    assert sorted(p.name for p in folder.glob("*.txt")) == ["seq0.txt", "seq0_time.txt"]  # nothing tracked
    code, out, _ = cli(capsys, *_test_args(root, results, "kcf", "--resume"))
    assert code == 0 and "2 sequences run, 1 skipped" in out
    check_consistent(folder)
    assert set(read_records(folder)["sequences"]) == set(gts)


def test_a_shard_of_another_tracker_into_a_folder_is_refused(bench, tmp_path, capsys):
    root, _ = bench
    results = tmp_path / "res"
    assert cli(capsys, *_test_args(root, results, "kcf"))[0] == 0
    record_file = results / "folder" / "kcf" / RECORD_NAME
    before = record_file.read_text()
    boxes = (results / "folder" / "kcf" / "seq1.txt").read_text()
    code, _, lines = cli(capsys, *_test_args(root, results, "mosse", "--name", "kcf", "--shard", "2/3"))
    assert code == 2
    assert "--shard 2/3" in _error(lines) and "'mosse'" in lines[0]
    assert record_file.read_text() == before and (results / "folder" / "kcf" / "seq1.txt").read_text() == boxes
    assert cli(capsys, *_test_args(root, results, "kcf", "--shard", "2/3"))[0] == 0  # the same run: fine


def test_eval_refuses_a_folder_whose_sequences_come_from_two_runs(bench, tmp_path, capsys):
    root, _ = bench
    results = tmp_path / "res"
    assert cli(capsys, *_test_args(root, results, "kcf"))[0] == 0
    # hift test refuses to mix runs in one folder; another tool (or an older hift) may have
    folder = results / "folder" / "kcf"
    mosse = RunRecords(folder, {"tracker": "mosse"}).start()
    (folder / "seq1.txt").write_text((folder / "seq0.txt").read_text())
    mosse.finished("seq1")
    code, out, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results)
    assert code == 2 and out == ""
    line = _error(lines)
    assert "mixes the results of 2 runs" in line and "seq0: tracker 'kcf'" in line and "seq1: tracker 'mosse'" in line


def test_records_of_the_older_format_stand_for_every_result_present(tmp_path):
    folder = tmp_path / "kcf"
    folder.mkdir()
    for name in ("a", "b"):
        (folder / f"{name}.txt").write_text("1,2,3,4\n")
    (folder / RECORD_NAME).write_text(json.dumps({"tracker": "kcf"}))
    check_consistent(folder)
    with pytest.raises(InputError, match="tracker 'kcf', this run 'mosse'"):
        RunRecords(folder, {"tracker": "mosse"}, resume=True).start()
    records = RunRecords(folder, {"tracker": "kcf"}, resume=True).start()
    records.finished("c")
    stored = json.loads((folder / RECORD_NAME).read_text())
    assert stored["format"] == 2 and set(stored["sequences"]) == {"a", "b", "c"}
    assert len(set(stored["sequences"].values())) == 1


def test_a_result_written_just_before_a_kill_belongs_to_the_run_that_started_last(tmp_path):
    folder = tmp_path / "kcf"
    RunRecords(folder, {"tracker": "kcf"}).start()
    (folder / "a.txt").write_text("1,2,3,4\n")  # renamed into place, then killed before its entry
    # a plain run of another tracker starts: "a" stays kcf's, so scoring it with mosse's is refused
    mosse = RunRecords(folder, {"tracker": "mosse"}).start()
    (folder / "b.txt").write_text("1,2,3,4\n")
    mosse.finished("b")
    with pytest.raises(InputError, match="mixes the results of 2 runs"):
        check_consistent(folder)
    check_consistent(folder, ["b"])


def test_a_record_write_cut_off_by_a_kill_is_cleaned_up_by_the_next_run(tmp_path):
    import subprocess
    import sys

    from hift.io.atomic import _HOST

    folder = tmp_path / "kcf"
    RunRecords(folder, {"tracker": "kcf"}).begin()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = folder / f"..hift_run.{_HOST}-{dead}-abcdefgh.tmp.json"
    stale.write_text('{"format": 2, "cur')
    RunRecords(folder, {"tracker": "kcf"}, resume=True).start()
    assert sorted(p.name for p in folder.iterdir()) == [RECORD_NAME]
