"""Small things a user sees: hift's one colour in plots, the report and videos; the speed plot's
range and labels; `hift eval`'s first line; `hift export` without the onnx extra; the training
bar's pairs/s."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import shared_path
from hift.cli.main import main
from hift.evaluation import plots
from hift.io.overlay import TRACKER_COLOUR


def _scores(precision: float):
    """SequenceScores-like scores with ``precision`` at 20 px (curves of the right length)."""
    from hift.evaluation import conventions as conv

    return SimpleNamespace(success_auc=precision / 2, precision_20=precision, norm_precision_20=precision,
                           success_curve=np.linspace(1, 0, len(conv.SUCCESS_THRESHOLDS)),
                           precision_curve=np.linspace(0, precision, len(conv.PRECISION_THRESHOLDS)))


def _report(trackers):
    from hift.evaluation.report import Report, TrackerScores

    return Report("DTB70", "hift", {name: TrackerScores(name, _scores(p), fps, n_sequences=1)
                                    for name, (p, fps) in trackers.items()}, 1)


def test_hift_has_one_colour_in_every_plot_report_and_video():
    bgr_as_rgb = tuple(c / 255 for c in reversed(TRACKER_COLOUR))
    alone = plots.tracker_styles(["hift"])["hift"][0]
    among = plots.tracker_styles(["Ocean", "SiamAPN", "hift", "AutoTrack", "DaSiamRPN"])
    assert alone == among["hift"][0] == bgr_as_rgb
    many = plots.tracker_styles([f"T{k:02d}" for k in range(30)] + ["hift"])
    assert [name for name, (colour, _) in many.items() if colour == bgr_as_rgb] == ["hift"]
    demo = plots.report_figures(_report({"hift": (0.9, 30.0)}))  # what hift demo plots
    big = plots.report_figures(_report({"hift": (0.9, 30.0), "AutoTrack": (0.7, 50.0), "ARCF": (0.6, 20.0)}))
    for (_, one), (_, other) in zip(demo, big):
        line_of = {line.get_label().split("] ")[1]: line.get_color() for line in one.axes[0].get_lines()}
        other_of = {line.get_label().split("] ")[1]: line.get_color() for line in other.axes[0].get_lines()}
        assert tuple(line_of["hift"]) == tuple(other_of["hift"]) == bgr_as_rgb


def test_speed_plot_keeps_markers_off_the_borders_and_labels_off_the_title():
    report = _report({"hift": (0.993, 28.0), "SiamAPN": (0.95, 180.0), "AutoTrack": (0.97, 55.0)})
    fig = plots.speed_figure(report)
    ax = fig.axes[0]
    fig.canvas.draw()
    bottom, top = ax.get_ylim()
    for t in report.trackers.values():
        assert bottom + 0.1 * (top - bottom) < t.precision_20 < top - 0.1 * (top - bottom)
    assert all(tick <= 1.0 for tick in ax.get_yticks())
    renderer = fig.canvas.get_renderer()
    title, frame = ax.title.get_window_extent(renderer), ax.get_window_extent(renderer)
    labels = [text.get_window_extent(renderer) for text in ax.texts]
    assert len(labels) == 3
    for label in labels:
        assert not label.overlaps(title) and label.y1 < frame.y1 and frame.x0 <= label.x0 and label.x1 <= frame.x1
    assert plots.padded_range(0.9, 1.0) == pytest.approx((0.875, 1.025))


def test_eval_prints_a_header_before_its_bar_and_the_table_first_on_stdout(capsys):
    root = shared_path("data", "benchmarks", "DTB70")
    results = shared_path("data", "benchmarks", "results")
    assert main(["eval", "--dataset", "DTB70", "--root", str(root), "--results", str(results),
                 "--trackers", "SiamAPN"]) == 0
    captured = capsys.readouterr()
    header = captured.err.index("hift eval: scoring SiamAPN of ")
    assert header < captured.err.index("scoring DTB70: ")  # the bar comes after the header
    first_err = captured.err.lstrip("\r").splitlines()[0]
    assert "%|" not in first_err and "result/s" not in first_err
    first_out = captured.out.splitlines()[0]
    assert "result/s" not in first_out and "%|" not in first_out and "DTB70" in captured.out


def test_export_without_the_onnx_extra_fails_before_loading_the_model(tmp_path, monkeypatch, capsys):
    import hift.io.checkpoint as checkpoint

    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx: ImportError, as without the extra
    monkeypatch.setattr(checkpoint, "load_model", lambda *a, **k: pytest.fail("the model was loaded"))
    monkeypatch.setattr(checkpoint, "read_checkpoint", lambda *a, **k: pytest.fail("the checkpoint was read"))
    assert main(["export", "--format", "onnx", str(tmp_path / "onnx"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hift-tracker[onnx]" in err[0] and "onnx" in err[0]
    assert not (tmp_path / "onnx").exists()


def test_training_bar_pairs_per_second_is_the_summarys(monkeypatch):
    """The bar's pairs/s: the pairs of this run over its seconds so far, the summary's definition
    (slow steps such as a validation count as they do in the summary)."""
    from hift.training import logs

    clock = iter([100.0, 101.0, 102.0, 112.0, 113.0])
    monkeypatch.setattr(logs.time, "perf_counter", lambda: next(clock))
    meter = logs.RunMeter(start_step=0, start_time=logs.time.perf_counter())  # starts at 100 s
    rates = [meter.record({"total": 1.0}, 0.01, 4)["pairs_per_s"] for _ in range(4)]
    assert rates == pytest.approx([4 / 1, 8 / 2, 12 / 12, 16 / 13])
    summary_rate = 4 * 4 / (113.0 - meter.start_time)  # _run_summary's steps_run * batch / elapsed
    assert rates[-1] == pytest.approx(summary_rate)
