"""`hift test` and `hift eval` against the track/eval audit: a process-group SIGTERM with
--workers, time files that cannot time their result, NaN boxes under got10k_ao, outputs checked
before scoring, peer model files checked when the tracker is built, a plain run into another
run's folder, and the interrupted line saying how much finished."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import HeldRun, shared_path
from test_reliability_eval import cli, make_benchmark, one_line_error

REPO = Path(__file__).resolve().parents[1]


def _test_args(root, results, tracker, *extra):
    return ["test", "--dataset", "folder", "--root", str(root), "--tracker", tracker, "--results", str(results),
            "--quiet", *map(str, extra)]


def _group_alive(group: int) -> list:
    """Processes of the process group ``group`` that are alive (not zombies), from /proc."""
    alive = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) ": state, ppid, pgrp, ...
        if int(fields[2]) == group and fields[0] != "Z":
            alive.append(int(entry.name))
    return alive


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_sigterm_to_the_process_group_ends_a_run_with_workers(tmp_path):
    root = tmp_path / "bench"
    make_benchmark(root, n_sequences=3, n_frames=8)
    results = tmp_path / "res"
    env = {**os.environ, "PYTHONPATH": str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    # held when the first finished sequence is recorded (the record's 2nd write); meanwhile the
    # workers finish the rest and wait idle for work, where a signal used to leave the pool stuck
    held = HeldRun(tmp_path / "barrier", _test_args(root, results, "kcf", "--workers", "2", "--threads", "1"),
                   after_replace=".hift_run.json", count=2, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                   text=True, env=env, start_new_session=True)
    try:
        held.wait_held(timeout=120)
        time.sleep(1.5)
        os.killpg(held.pid, signal.SIGTERM)  # as timeout, Slurm's scancel and systemd send it
        try:
            _, stderr = held.process.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            pytest.fail("hift test --workers 2 did not end within 20 s of a process-group SIGTERM")
        assert held.process.returncode == 143, stderr
        folder = results / "folder" / "kcf"
        finished = sorted(p.stem for p in folder.glob("seq?.txt"))
        lines = stderr.strip().splitlines()
        assert lines[-1] == (f"hift: interrupted: {len(finished)} of 3 sequences finished, kept in {folder}; "
                             "run the same command with --resume to finish"), lines
        assert not any("Traceback" in line for line in lines)
        deadline = time.monotonic() + 10
        while _group_alive(held.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _group_alive(held.pid) == [], "worker processes outlived the run"
    finally:
        try:
            os.killpg(held.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


@pytest.fixture
def timed_results(tmp_path, capsys):
    """A benchmark of 3 sequences and kcf's results on it, as tracker folder ``x``."""
    root = tmp_path / "bench"
    make_benchmark(root, n_sequences=3, n_frames=8)
    assert cli(capsys, *_test_args(root, tmp_path / "res", "kcf", "--name", "x"))[0] == 0
    return root, tmp_path / "res", tmp_path / "res" / "folder" / "x"


def _fps(capsys, root, results, *extra):
    code, out, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results,
                           "--quiet", "--json", "-", *extra)
    assert code == 0, lines
    return json.loads(out[out.index("{"):])["trackers"]["x"]["fps"], lines


@pytest.mark.parametrize("damage", ["short", "empty", "missing", "negative", "nan"])
def test_a_time_file_that_cannot_time_its_result_is_named_and_left_out_of_fps(timed_results, capsys, damage):
    root, results, folder = timed_results
    times = folder / "seq1_time.txt"
    lines = times.read_text().splitlines()
    if damage == "short":
        times.write_text("\n".join(lines[:2]) + "\n")
    elif damage == "empty":
        times.write_text("")
    elif damage == "missing":
        times.unlink()
    else:
        lines[2] = "-5.0" if damage == "negative" else "nan"
        times.write_text("\n".join(lines) + "\n")
    kept = [np.loadtxt(folder / f"seq{i}_time.txt") for i in (0, 2)]
    fps, warnings = _fps(capsys, root, results)
    assert fps == pytest.approx(sum(len(t) for t in kept) / sum(t.sum() for t in kept))
    named = [line for line in warnings if line.startswith("hift: warning:") and "seq1" in line]
    assert len(named) == 1 and "left out of FPS" in named[0], warnings
    assert (f"{times}:3:" if damage in ("negative", "nan") else str(folder / "seq1")) in named[0]


def test_fps_is_unavailable_when_no_time_file_is_usable(timed_results, capsys):
    root, results, folder = timed_results
    for path in folder.glob("*_time.txt"):
        path.write_text("-1\n" * 8)
    fps, warnings = _fps(capsys, root, results)
    assert fps is None
    assert sum("left out of FPS" in line for line in warnings) == 3


def test_a_nan_box_under_got10k_ao_is_a_failed_frame(timed_results, capsys):
    from hift.evaluation.got10k_metrics import box_iou_eps

    assert box_iou_eps(np.array([[np.nan] * 4]), np.array([[1.0, 1, 5, 5]])).tolist() == [0.0]
    root, results, folder = timed_results
    result = folder / "seq0.txt"
    lines = result.read_text().splitlines()

    def ao(line):
        result.write_text("\n".join(lines[:3] + [line] + lines[4:]) + "\n")
        code, out, err = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results, "--quiet",
                             "--convention", "got10k_ao", "--json", "-")
        assert code == 0, err
        return json.loads(out[out.index("{"):])["trackers"]["x"]["ao"], err

    far, _ = ao("-1000,-1000,1,1")  # overlap 0
    nan, warnings = ao("nan,nan,nan,nan")
    assert any("NaN values, scored as failed frames" in line for line in warnings)
    assert nan is not None and nan == pytest.approx(far)


@pytest.mark.parametrize("option", ["--json", "--markdown", "--plots"])
def test_eval_outputs_are_checked_before_any_scoring(timed_results, tmp_path, capsys, option):
    root, results, _ = timed_results
    (tmp_path / "a_folder").mkdir()
    (tmp_path / "a_file").write_text("kept\n")
    bad = tmp_path / ("a_file" if option == "--plots" else "a_folder")
    code, out, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results, "--quiet",
                           "--latex", tmp_path / "ok.tex", option, bad)
    assert code == 2
    assert out == ""  # no table: nothing was scored
    one_line_error(lines, option, bad)
    assert not (tmp_path / "ok.tex").exists()  # nor any output written before the bad one failed
    assert (tmp_path / "a_file").read_text() == "kept\n"


def _peer_run(capsys, tmp_path, tracker, *options):
    root = tmp_path / "bench"
    if not root.exists():
        make_benchmark(root, n_sequences=1, n_frames=4, size=(96, 128))
    return cli(capsys, *_test_args(root, tmp_path / "res", tracker, "--threads", "1", *options))


def test_a_nano3_weights_file_that_does_not_load_is_one_line(tmp_path, capsys):
    onnx = shared_path("peers", "vittrack", "vitTracker.onnx")
    code, _, lines = _peer_run(capsys, tmp_path, "nano3", "--nano3-dir", onnx)
    assert code == 2 and len(lines) == 1, lines
    line = one_line_error(lines, onnx, "--nano3-dir", "nanotrackv3_state_dict.pt")
    assert "weights_only" not in line and "--weights" not in line
    assert not (tmp_path / "res").exists()


def test_a_peer_model_file_that_is_not_the_peers_model_fails_when_the_tracker_is_built(tmp_path, capsys):
    vit = shared_path("peers", "vittrack", "vitTracker.onnx")
    v2 = shared_path("peers", "nanotrack_v2")
    truncated = tmp_path / "trunc.onnx"
    truncated.write_bytes(vit.read_bytes()[:100000])
    head_v3 = shared_path("peers", "nanotrack_v3", "nanotrack_head.onnx")
    cases = [("vit", ["--vit-dir", truncated], ["--vit-dir", truncated]),
             ("vit", ["--vit-dir", head_v3], ["--vit-dir", head_v3, "not VitTrack's model"]),
             ("nano", ["--nano-backbone", v2 / "nanotrack_head_sim.onnx", "--nano-head",
                       v2 / "nanotrack_backbone_sim.onnx"], ["--nano-backbone", "--nano-head", "not NanoTrack v2's"])]
    for tracker, options, needles in cases:
        code, _, lines = _peer_run(capsys, tmp_path, tracker, *options)
        assert code == 2, lines
        line = one_line_error(lines, *needles)
        assert "img" not in line and "0001.jpg" not in line  # not blamed on a frame
        assert not (tmp_path / "res").exists()  # refused before any results folder is made


def test_a_plain_run_into_another_runs_folder_is_refused(tmp_path, capsys):
    root = tmp_path / "bench"
    make_benchmark(root, n_sequences=2, n_frames=6)
    results = tmp_path / "res"
    folder = results / "folder" / "kcf"
    assert cli(capsys, *_test_args(root, results, "kcf"))[0] == 0
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    code, _, lines = cli(capsys, *_test_args(root, results, "mosse", "--name", "kcf", "--sequences", "seq1"))
    assert code == 2
    one_line_error(lines, str(folder), "tracker 'kcf', this run 'mosse'", "--resume", "another --results")
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before  # nothing tracked, nothing written
    assert cli(capsys, *_test_args(root, results, "kcf", "--sequences", "seq1"))[0] == 0  # the same run: fine
    code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results, "--quiet")
    assert code == 0, lines
