"""Mouse selection of the first box (``hift track`` without ``--init``): instructions in the window
and on standard error, nothing on standard output, Esc and Ctrl-C end it (exit 130, one line),
and a loop of short waits so that SIGINT is seen (issue 29, defect 15)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hift.errors import Cancelled
from hift.io.display import BoxSelection, opencv_has_gui

REPO = Path(__file__).resolve().parents[1]


class FakeGui:
    """Stands for OpenCV's windows: ``waitKey`` plays back ``script`` (a key code, or a callable
    run then, e.g. mouse events), drawing calls are recorded."""

    def __init__(self, script):
        self.script, self.shown, self.texts, self.destroyed, self.callback = list(script), [], [], [], None

    def imshow(self, title, image):
        self.shown.append(image)

    def setMouseCallback(self, title, callback):
        self.callback = callback

    def waitKey(self, ms):
        assert 0 < ms <= 100  # short waits: a signal is handled between them
        step = self.script.pop(0) if self.script else 27
        if callable(step):
            step(self)
            return -1
        return step

    def destroyWindow(self, title):
        self.destroyed.append(title)

    def rectangle(self, canvas, a, b, color, thickness):
        canvas[a[1]:b[1], a[0]:b[0]] = 255

    def putText(self, canvas, text, *args):
        self.texts.append(text)


def _drag(x0, y0, x1, y1):
    def play(gui):
        gui.callback(1, x0, y0)
        gui.callback(0, (x0 + x1) // 2, (y0 + y1) // 2)
        gui.callback(4, x1, y1)
    return play


FRAME = np.zeros((40, 60, 3), np.uint8)


def test_a_dragged_box_is_returned_on_enter_and_instructions_go_to_stderr(capsys):
    gui = FakeGui([-1, _drag(50, 30, 10, 5), 13])
    assert BoxSelection(FRAME, gui=gui).run() == (10.0, 5.0, 40.0, 25.0)
    captured = capsys.readouterr()
    assert captured.out == "" and "drag a box" in captured.err and "Esc or Ctrl-C cancels" in captured.err
    assert any("Esc" in text for text in gui.texts) and gui.destroyed


def test_enter_without_a_box_waits_and_a_box_is_clipped_to_the_frame():
    gui = FakeGui([13, 32, _drag(-20, -20, 500, 500), 32])
    assert BoxSelection(FRAME, gui=gui).run() == (0.0, 0.0, 60.0, 40.0)


def test_escape_cancels_with_exit_130_and_ctrl_c_interrupts():
    with pytest.raises(Cancelled) as caught:
        BoxSelection(FRAME, gui=FakeGui([-1, _drag(1, 1, 9, 9), 27])).run()
    assert caught.value.exit_code == 130 and "cancelled" in str(caught.value)

    def ctrl_c(gui):
        raise KeyboardInterrupt

    gui = FakeGui([-1, ctrl_c])
    with pytest.raises(KeyboardInterrupt):
        BoxSelection(FRAME, gui=gui).run()
    assert gui.destroyed  # the window is closed on the way out


XVFB = shutil.which("xvfb-run")


@pytest.mark.skipif(not opencv_has_gui(), reason="this OpenCV build is headless (no windows): the gui extra")
@pytest.mark.skipif(XVFB is None, reason="needs xvfb-run (apt-get install -y xvfb) for a virtual display")
@pytest.mark.parametrize("sig", [signal.SIGINT], ids=["ctrl-c"])
def test_ctrl_c_ends_the_selection_window_under_xvfb(tmp_path, sig):
    import cv2

    frames = tmp_path / "frames"
    frames.mkdir()
    for index in range(3):
        cv2.imwrite(str(frames / f"{index:04d}.png"), np.full((48, 64, 3), 40 * index, np.uint8))
    barrier = tmp_path / "shown"
    # the child says on stderr when the window is up; the test then sends the signal
    code = ("import sys, hift.io.display as d\n"
            "real = d.BoxSelection.run\n"
            "def run(self):\n"
            f"    open({str(barrier)!r}, 'w').write(str(__import__('os').getpid()))\n"
            "    return real(self)\n"
            "d.BoxSelection.run = run\n"
            "from hift.cli.main import main\n"
            f"sys.exit(main(['track', {str(frames)!r}, '--weights', 'none.pt']))\n")
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    process = subprocess.Popen([XVFB, "-a", sys.executable, "-c", code], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    import time

    deadline = time.monotonic() + 60
    while not (barrier.exists() and barrier.read_text()):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    os.kill(int(barrier.read_text()), sig)  # the Python child, not xvfb-run: a signal before the loop ends it too
    out, err = process.communicate(timeout=30)
    assert out == ""  # OpenCV's own "Select a ROI" lines do not reach standard output
    assert process.returncode == 130, err
    assert err.strip().splitlines()[-1] == "hift: interrupted", err
