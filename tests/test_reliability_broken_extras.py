"""An extra that is installed but does not import (a shared library that fails to load raises
anything, not only ImportError) is no backend for ``auto`` and ``hift bench``, and a command that
needs it says so in one line (exit 2), as ``hift doctor`` reports it; doctor also says when the
display that is set does not answer."""

import os
import subprocess
import sys


def _run(tmp_path, *args):
    broken = tmp_path / "site" / "onnxruntime"
    broken.mkdir(parents=True, exist_ok=True)
    (broken / "__init__.py").write_text('raise RuntimeError("simulated: libonnxruntime.so cannot be loaded")\n')
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "site"), "HIFT_CACHE_DIR": str(tmp_path / "cache")}
    return subprocess.run([sys.executable, "-m", "hift", *args], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=300)


def test_bench_runs_without_a_broken_onnxruntime_and_export_int8_names_it(tmp_path):
    bench = _run(tmp_path, "bench", "--threads", "1", "--quiet", "--frames", "2", "--repeats", "1")
    assert bench.returncode == 0, bench.stderr
    assert bench.stdout.strip().splitlines()[-1].startswith("hift bench:")
    export = _run(tmp_path, "export", "--format", "onnx", str(tmp_path / "out"), "--int8", "--quiet")
    lines = export.stderr.strip().splitlines()
    assert export.returncode == 2 and len(lines) == 1, export.stderr
    assert "needs onnxruntime, which is installed but does not import (RuntimeError: simulated" in lines[0]
    assert not (tmp_path / "out").exists()


def test_doctor_says_when_the_display_set_does_not_answer(tmp_path):
    import importlib.util

    import pytest

    if importlib.util.find_spec("pygame") is None:
        pytest.skip("pygame (the gui extra) is not installed: doctor reports no window system to probe")
    env = {k: v for k, v in os.environ.items() if k not in ("WAYLAND_DISPLAY", "SDL_VIDEODRIVER", "HIFT_WINDOW")}
    env["DISPLAY"] = ":77"  # no X server answers there
    doctor = subprocess.run([sys.executable, "-m", "hift", "doctor"], capture_output=True, text=True, env=env,
                            timeout=120)
    line = next(line for line in doctor.stdout.splitlines() if line.startswith("window for --show"))
    assert doctor.returncode == 0 and "display :77, which does not answer" in line, line
