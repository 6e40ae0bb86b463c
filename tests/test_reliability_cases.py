"""Bad input is one line and exit 2, and nothing is clamped silently (issue 29, defects 10-14, 16):
a binary config, duplicate YAML keys, a FIFO as SOURCE, an empty or negative --shard, names in the
Markdown report, an --init box off the frame, 1x1 frames, more --segments than a sequence has."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from hift.errors import ConfigError
from hift.config import read_yaml
from test_reliability_eval import cli, make_benchmark


def _only_error(lines, *words):
    assert len(lines) == 1 and lines[0].startswith("hift: error: "), lines
    for word in words:
        assert word in lines[0], lines
    return lines[0]


def test_a_binary_config_is_one_line_exit_2(tmp_path, capsys):
    config = tmp_path / "config.yaml"
    config.write_bytes(b"epochs: 1\n\xff\xfe\x00\x01garbage")
    code, _, lines = cli(capsys, "train", "--config", config, "--out", tmp_path / "run", "--dry-run")
    assert code == 2
    _only_error(lines, str(config), "not a YAML text file", "offset 10")


def test_duplicate_yaml_keys_are_refused(tmp_path, capsys):
    config = tmp_path / "dup.yaml"
    config.write_text("extends: cpu_smoke\nepochs: 1\nepochs: 2\n")
    code, _, lines = cli(capsys, "train", "--config", config, "--out", tmp_path / "run", "--dry-run")
    assert code == 2
    _only_error(lines, str(config), "key 'epochs' given twice (lines 2 and 3)")
    nested = tmp_path / "nested.yaml"
    nested.write_text("model:\n  d_model: 4\n  d_model: 8\n")
    with pytest.raises(ConfigError, match="'d_model' given twice"):
        read_yaml(nested)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs (POSIX)")
def test_a_fifo_as_source_is_refused_saying_what_it_is(tmp_path, capsys):
    fifo = tmp_path / "srcfifo"
    os.mkfifo(fifo)
    code, out, lines = cli(capsys, "track", fifo, "--init", "1,1,10,10")
    assert code == 2 and out == ""
    _only_error(lines, str(fifo), "is a FIFO (named pipe)")
    assert "no such file" not in lines[0]


def test_a_socket_or_a_device_as_source_is_refused_saying_what_it_is(tmp_path, capsys):
    import socket

    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(tmp_path / "srcsock"))
    sock.close()
    for source, kind in ((tmp_path / "srcsock", "is a socket"), ("/dev/zero", "is a device")):
        if not os.path.exists(source):
            continue
        code, out, lines = cli(capsys, "track", source, "--init", "1,1,10,10")
        assert code == 2 and out == ""  # at once: nothing is read from the device
        _only_error(lines, str(source), kind)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux)")
def test_boxes_to_a_full_device_are_one_line_exit_1(tmp_path, random_checkpoint, capsys):
    frames = _frames(tmp_path / "f", (48, 64, 3))
    code, _, lines = cli(capsys, "track", frames, "--init", "10,10,20,16", "--weights", random_checkpoint,
                         "--backend", "eager", "--quiet", "--boxes", "/dev/full")
    assert code == 1
    _only_error(lines, "/dev/full", "no space left on the device")


@pytest.mark.parametrize("box", ["nan,1,5,5", "1,1,inf,5"])
def test_a_non_finite_init_box_is_refused(tmp_path, random_checkpoint, capsys, box):
    frames = _frames(tmp_path / "f", (48, 64, 3))
    code, _, lines = cli(capsys, "track", frames, "--init", box, "--weights", random_checkpoint)
    assert code == 2
    _only_error(lines, "--init", "non-finite")


@pytest.mark.parametrize("shard", ["", "-1/2", "0/2", "3/2", "a/b"])
def test_bad_shards_are_one_line_exit_2(tmp_path, capsys, shard):
    root = tmp_path / "bench"
    make_benchmark(root, n_sequences=2, n_frames=4)
    code, out, lines = cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf",
                           "--results", tmp_path / "res", "--shard", shard, "--quiet")
    assert code == 2 and out == ""
    _only_error(lines, f"--shard: expected K/N with 1 <= K <= N (e.g. 1/4), got {shard!r}")
    assert not (tmp_path / "res").exists()


def test_the_markdown_report_escapes_names(tmp_path, capsys):
    root = tmp_path / "bench"
    make_benchmark(root, n_sequences=1, n_frames=4)
    name = "<svg onload=alert(1)>|x"
    assert cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf", "--results",
               tmp_path / "res", "--name", name, "--quiet")[0] == 0
    report = tmp_path / "r.md"
    code, _, _ = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", tmp_path / "res",
                     "--markdown", report)
    assert code == 0
    text = report.read_text()
    assert "<svg" not in text and "&lt;svg onload=alert(1)&gt;\\|x" in text
    row = next(line for line in text.splitlines() if "svg" in line)
    assert row.count(" | ") == row.replace("\\|", "").count(" | ")  # the name's | does not open a cell


def test_the_latex_report_escapes_every_special_character_of_a_name(tmp_path, capsys):
    root = tmp_path / "bench"
    make_benchmark(root, n_sequences=1, n_frames=4)
    name = "x^2 {a}~b_c"  # unescaped, ^ and the braces stop LaTeX
    assert cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf", "--results",
               tmp_path / "res", "--name", name, "--quiet")[0] == 0
    report = tmp_path / "r.tex"
    assert cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", tmp_path / "res",
               "--latex", report)[0] == 0
    row = next(line for line in report.read_text().splitlines() if line.startswith("x"))
    assert row.startswith(r"x\textasciicircum{}2 \{a\}\textasciitilde{}b\_c & "), row


def _frames(folder, shape, count=4):
    folder.mkdir()
    rng = np.random.default_rng(0)
    for index in range(count):
        cv2.imwrite(str(folder / f"{index:04d}.png"), rng.integers(0, 255, shape).astype(np.uint8))
    return folder


def test_an_init_box_reaching_outside_the_frame_is_clipped_with_a_warning(tmp_path, random_checkpoint, capsys):
    frames = _frames(tmp_path / "f", (48, 64, 3))
    out = tmp_path / "boxes.txt"
    code, _, lines = cli(capsys, "track", frames, "--init", "0,0,1e9,1e9", "--weights", random_checkpoint,
                         "--backend", "eager", "--boxes", out, "--quiet")
    assert code == 0, lines
    assert "hift track: warning: --init 0,0,1e+09,1e+09 reaches outside the first frame (64x48 pixels); " \
           "clipped to 0,0,64,48" in lines
    assert [float(v) for v in out.read_text().splitlines()[0].split(",")] == [0, 0, 64, 48]


def test_frames_smaller_than_the_smallest_box_are_said_in_one_line(tmp_path, random_checkpoint, capsys):
    frames = _frames(tmp_path / "tiny", (1, 1, 3))
    code, out, lines = cli(capsys, "track", frames, "--init", "0,0,1,1", "--weights", random_checkpoint,
                           "--backend", "eager", "--quiet")
    assert code == 0, lines
    said = [line for line in lines if "smaller than the tracker's smallest box" in line]
    assert said == ["hift track: warning: the first frame is 1x1 pixels, smaller than the tracker's smallest box "
                    "(10 pixels): its boxes may reach outside the frames"], lines


def test_more_segments_than_a_sequence_has_is_said_in_one_line(tmp_path, capsys):
    root = tmp_path / "bench"
    make_benchmark(root, n_sequences=2, n_frames=6)
    code, out, lines = cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf",
                           "--results", tmp_path / "res", "--segments", "1000", "--quiet")
    assert code == 0, lines
    said = [line for line in lines if "--segments 1000" in line]
    assert len(said) == 1 and said[0].startswith("hift: warning: --segments 1000: 2 sequences have fewer"), lines
