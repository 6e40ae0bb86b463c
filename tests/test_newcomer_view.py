"""What the live window and saved videos draw (render_view), the live window itself under SDL's
dummy video driver (no display needed), and `hift demo --show --save-video --overlay`."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from conftest import shared_path
from hift.cli.main import main
from hift.io import display, overlay
from hift.tracking.tracker import ScoreMap

GREEN_FIELD = (40, 170, 40)  # BGR footage of grass, where the old green legend text vanished


def _columns(mask):
    found = np.nonzero(mask.any(axis=0))[0]
    return int(found.min()), int(found.max())


def _rows(mask):
    found = np.nonzero(mask.any(axis=1))[0]
    return int(found.min()), int(found.max())


def test_caption_text_sits_on_its_backing_at_320x240():
    """The dark behind the caption covers its white text evenly on both sides (a shadow stroke
    thicker than the text drifts right of it, letter by letter: the doubled look)."""
    canvas = np.full((240, 320, 3), 128, np.uint8)
    overlay.draw_caption(canvas, overlay.caption_lines(46, 0.652), [])
    top = canvas[:40]
    white, dark = np.all(top > 200, axis=2), np.all(top < 60, axis=2)
    (white_left, white_right), (dark_left, dark_right) = _columns(white), _columns(dark)
    assert 1 <= white_left - dark_left <= 8 and 1 <= dark_right - white_right <= 8
    (white_top, white_bottom), (dark_top, dark_bottom) = _rows(white), _rows(dark)
    assert 1 <= white_top - dark_top <= 8 and 1 <= dark_bottom - white_bottom <= 8


def test_legend_label_is_white_on_dark_over_green_footage():
    frame = np.full((240, 320, 3), GREEN_FIELD, np.uint8)
    canvas = overlay.render_view(frame, (150, 120, 40, 30), 7, 0.5)
    label = "hift"
    lines = overlay.caption_lines(7, 0.5)
    scale = overlay.caption_scale(240)
    gap, top = max(1, int(round(3 * scale))), max(1, int(round(3 * scale)))
    scratch = np.zeros_like(canvas)
    for line in lines:
        top = overlay.draw_label(scratch, line, gap, top, scale)[1] + gap
    right, bottom = overlay.draw_label(scratch, label, gap, top, scale * 0.8)
    behind = canvas[top:bottom, gap:right].astype(int)
    assert not np.any(np.all(behind == GREEN_FIELD, axis=2))  # no footage shows between the letters
    spread = behind.max(axis=2) - behind.min(axis=2)
    assert spread.max() <= 8  # grey levels only: white text anti-aliased onto the dark panel
    assert behind.max() >= 200 and behind.min() <= 40  # text and panel: a high contrast


def test_render_view_draws_box_caption_speed_backend_and_status():
    frame = np.full((240, 320, 3), 128, np.uint8)
    box = (150, 120, 40, 30)
    plain = overlay.render_view(frame, None, 3)
    canvas = overlay.render_view(frame, box, 3, 0.61, fps=24.0, backend="fused", status=overlay.STARTING)
    for edge in (120, 150):  # the box's top and bottom
        assert (canvas[edge, 160:180] == overlay.TRACKER_COLOUR).all()
    assert (canvas[135, 165:185] == 128).all()  # inside the box: the frame
    # four caption lines (frame and score, speed and backend, status) and the legend: taller than one line
    dark_rows = np.nonzero(np.all(canvas[:, :100] < 60, axis=2).any(axis=1))[0]
    plain_rows = np.nonzero(np.all(plain[:, :100] < 60, axis=2).any(axis=1))[0]
    assert dark_rows.max() > 3 * plain_rows.max()
    assert overlay.caption_lines(3, 0.61, 24.0, "fused", overlay.STARTING) == [
        "frame 3  score 0.610", "24.0 FPS fused", overlay.STARTING]
    assert overlay.caption_lines(1) == ["frame 1"]


def test_the_heat_map_says_which_map_it_is():
    scores = np.linspace(0.05, 0.8, 121).reshape(11, 11)
    seen = ScoreMap(scores, (100, 60, 110, 110), 0.7)
    frame = np.full((240, 320, 3), 128, np.uint8)
    with_map = overlay.render_view(frame, (140, 100, 30, 30), 5, 0.7, score_map=seen)
    without = overlay.render_view(frame, (140, 100, 30, 30), 5, 0.7)
    assert overlay.MAP_NAME in overlay.map_legend(scores) and "0.05-0.80" in overlay.map_legend(scores)
    assert np.abs(with_map[150:165, 180:200].astype(int) - 128).mean() > 20  # the map is drawn
    caption_rows = lambda c: np.nonzero(np.all(c[:, :60] < 60, axis=2).any(axis=1))[0].max()  # noqa: E731
    assert caption_rows(with_map) > caption_rows(without)  # and its legend line


def test_the_score_map_is_the_networks_score_not_the_windowed_one(one_torch_thread):
    """The heat map shows the classification score before the cosine window: changing the
    window's weight changes the choice, never the map."""
    from hift.io.checkpoint import default_weights_path, load_model
    from hift.io.frames import read_image
    from hift.tracking.tracker import HiFTTracker, TrackerParams

    root = shared_path("data", "benchmarks", "DTB70", "Gull2")
    frames = [read_image(p) for p in sorted((root / "img").iterdir())[:2]]
    init = [float(v) for v in (root / "groundtruth_rect.txt").read_text().split("\n")[0].replace(",", " ").split()]
    model = load_model(default_weights_path())
    maps = []
    for influence in (0.0, 0.95):
        tracker = HiFTTracker(model, params=TrackerParams(window_influence=influence, online_filter=False,
                                                          template_update=0.0))
        tracker.init(frames[0], init)
        tracker.update(frames[1])
        maps.append(tracker.last_score_map().scores)
    assert np.allclose(maps[0], maps[1], atol=1e-6)
    window = np.outer(np.hanning(11), np.hanning(11))
    assert abs(np.corrcoef(maps[0].ravel(), window.ravel())[0, 1]) < 0.99


def test_rate_meter_counts_frames_per_second_of_the_last_frames():
    times = iter([0.0, 0.1, 0.2, 0.3, 1.3])
    meter = display.RateMeter(frames=3, clock=lambda: next(times))
    assert meter.tick() is None
    assert meter.tick() == pytest.approx(10.0) and meter.tick() == pytest.approx(10.0)
    assert meter.tick() == pytest.approx(10.0)
    assert meter.tick() == pytest.approx(3 / 1.2)  # the oldest frame dropped out


@pytest.fixture
def dummy_video(monkeypatch):
    """pygame on SDL's dummy video driver: windows open and draw, nothing is displayed."""
    monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    pytest.importorskip("pygame", reason="the gui extra (pygame) is not installed")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv(display.WINDOW_ENV, "pygame")


def test_live_window_shows_the_first_frame_starting_then_the_tracked_ones(dummy_video):
    frame = np.full((240, 320, 3), GREEN_FIELD, np.uint8)
    window = display.LiveWindow("hift test", backend="eager")
    try:
        window.show_starting(frame, (140, 150, 30, 20))
        starting = window.last_canvas
        assert np.array_equal(window._screen.shown(), starting)  # what was drawn reached the window
        assert (starting[150, 145:165] == overlay.TRACKER_COLOUR).all()
        window.show(frame, (142, 150, 30, 20), 2, 0.9)
        window.show(frame, (144, 150, 30, 20), 3, 0.8)
        tracked = window.last_canvas
        assert np.array_equal(window._screen.shown(), tracked) and not window.closed_by_user
        bare = overlay.render_view(frame, (144, 150, 30, 20), 3, 0.8)  # no speed, no backend
        lowest_dark_row = lambda c: np.nonzero(np.all(c[:, :30] < 60, axis=2).any(axis=1))[0].max()  # noqa: E731
        assert lowest_dark_row(tracked) > lowest_dark_row(bare)  # the line "F FPS eager" under the caption
        assert not np.array_equal(tracked, starting)
    finally:
        window.close()


def test_q_in_the_window_stops(dummy_video):
    import pygame

    frame = np.zeros((60, 80, 3), np.uint8)
    window = display.LiveWindow("hift test")
    try:
        window.show_starting(frame)
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_q, mod=0, unicode="q", scancode=20))
        window.show(frame, None, 2)
        assert window.closed_by_user
    finally:
        window.close()


def test_a_display_nobody_answers_on_is_one_line_not_a_hidden_window(monkeypatch):
    monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    pytest.importorskip("pygame", reason="the gui extra (pygame) is not installed")
    monkeypatch.setenv("DISPLAY", ":987")  # no X server there
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    monkeypatch.setenv(display.WINDOW_ENV, "pygame")
    window = display.LiveWindow("hift test")
    with pytest.raises(display.InputError, match=r"--show: cannot open a window with pygame .*:987"):
        window.show_starting(np.zeros((60, 80, 3), np.uint8))


def test_show_without_any_window_system_is_one_line_naming_the_gui_extra(monkeypatch):
    monkeypatch.setattr(display, "window_system", lambda: None)
    with pytest.raises(display.InputError, match=r"hift-tracker\[gui\]"):
        display.require_live_view("--show")


def _clip(tmp_path, count=5):
    source = shared_path("data", "benchmarks", "DTB70", "Gull2")
    clip = tmp_path / "Gull2"
    (clip / "img").mkdir(parents=True)
    for image in sorted((source / "img").iterdir())[:count]:
        shutil.copy(image, clip / "img" / image.name)
    lines = (source / "groundtruth_rect.txt").read_text().splitlines()[:count]
    (clip / "groundtruth_rect.txt").write_text("\n".join(lines) + "\n")
    return clip / "img"


def test_demo_takes_show_save_video_and_overlay(tmp_path, dummy_video, monkeypatch, capsys):
    from test_eval_overlay import video_frames

    shown = []
    real_present = display.LiveWindow._present
    monkeypatch.setattr(display.LiveWindow, "_present",
                        lambda self, canvas: (shown.append(canvas), real_present(self, canvas))[1])
    video = tmp_path / "elsewhere" / "clip.mp4"
    video.parent.mkdir()
    out = tmp_path / "out"
    assert main(["demo", "--source", str(_clip(tmp_path)), "--out", str(out), "--threads", "1", "--quiet",
                 "--show", "--save-video", str(video), "--overlay", "score", "--backend", "eager"]) == 0
    assert str(video) in capsys.readouterr().out
    assert not (out / "tracked.mp4").exists() and len(video_frames(video)) == 5
    assert len(shown) == 1 + 5  # the first frame at once ("starting"), then every tracked frame
    assert [c.shape for c in shown] == [shown[0].shape] * 6


def test_demo_show_without_a_window_fails_before_the_model_loads(tmp_path, monkeypatch, capsys):
    import hift.factory as factory

    monkeypatch.setattr(display, "window_system", lambda: None)
    monkeypatch.setattr(factory, "build_tracker", lambda *a, **k: pytest.fail("the model was loaded"))
    assert main(["demo", "--out", str(tmp_path / "out"), "--show"]) == 2
    assert "hift-tracker[gui]" in capsys.readouterr().err


def test_closing_the_demo_window_stops_and_scores_the_frames_tracked(tmp_path, dummy_video, monkeypatch, capsys):
    real_present, shown = display.LiveWindow._present, []

    def present_then_close(self, canvas):  # the user closes the window on the third picture
        real_present(self, canvas)
        shown.append(canvas)
        self.closed_by_user = self.closed_by_user or len(shown) >= 3

    monkeypatch.setattr(display.LiveWindow, "_present", present_then_close)
    out = tmp_path / "out"
    assert main(["demo", "--source", str(_clip(tmp_path, count=8)), "--out", str(out), "--threads", "1", "--quiet",
                 "--show", "--backend", "eager"]) == 0
    text = capsys.readouterr().out
    boxes = (out / "boxes.txt").read_text().splitlines()
    assert len(boxes) == 2 and "stopped in the window" in text and "success AUC" in text  # "starting", 2 frames
