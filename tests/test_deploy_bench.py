"""``hift bench --frames 5 --json`` writes the issue's schema; the FLOP count and the stage split."""

import json
import subprocess
import sys

import numpy as np
import pytest

from hift.deploy.bench import bench_sequence, time_tracker

SCHEMA = {"backend", "threads", "fps", "stages_ms", "gflop_per_frame", "achieved_gflops", "peak_gflops"}


def test_bench_json_has_the_schema(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "hift", "bench", "--backbone", "alexnet", "--frames", "5", "--repeats", "1", "--threads", "2",
                           "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "FPS end to end" in proc.stdout.strip().splitlines()[-1]
    result = json.loads(out.read_text())
    assert SCHEMA <= set(result)
    assert result["backend"] == "fused" and result["threads"] == 2
    assert set(result["stages_ms"]) == {"crop", "backbone", "head", "post"}
    assert all(v >= 0 for v in result["stages_ms"].values()) and result["stages_ms"]["backbone"] > 0
    assert result["fps"] > 0 and result["peak_gflops"] > 0
    # the published AlexNet HiFT at search 287: 11.4 GFLOP backbone + 1.8 head
    assert abs(result["gflop_per_frame"] - 13.2) < 0.1
    assert result["achieved_gflops"] == pytest.approx(result["gflop_per_frame"] * result["fps"])
    if "random weights" not in result["weights"]:
        assert "default" in result["weights"]


def test_bench_rejects_bad_arguments():
    proc = subprocess.run([sys.executable, "-m", "hift", "bench", "--frames", "1"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


def test_stage_times_add_up_to_the_update_time():
    from hift.deploy.backends import make_backend
    from hift.models.hift import build_model
    from hift.tracking.tracker import HiFTTracker

    model = build_model().eval()
    frames, boxes, _ = bench_sequence(4, size=(240, 320))
    backend = make_backend("eager", model, "cpu")
    run = time_tracker(lambda: HiFTTracker(backend=backend), frames, boxes[0], split_stages=True)
    assert set(run.stages_ms) == {"crop", "backbone", "head", "post"}
    assert run.stages_ms["crop"] > 0 and run.stages_ms["backbone"] > run.stages_ms["crop"]
    total_ms = 1e3 / run.fps
    assert sum(run.stages_ms.values()) == pytest.approx(total_ms, rel=1e-6)
    assert len(run.boxes) == 3 and np.all(np.isfinite(run.boxes))
