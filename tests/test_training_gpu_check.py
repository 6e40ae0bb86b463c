"""scripts/gpu_train_check.py (the GPU run of the paper preset on shared/data) on the CPU with 2
steps: both runs train, report pairs/s and the probe loss, and the exit status says whether the
probe loss fell (whether it falls in 2 steps from a random start is not asserted; on a GPU the
script runs 300)."""

import json
import os
import subprocess
import sys
from pathlib import Path

from conftest import shared_path

REPO = Path(__file__).resolve().parents[1]


def test_gpu_train_check_runs_two_steps_on_the_cpu(tmp_path):
    data = shared_path("data")
    out = tmp_path / "check.json"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO / "src"))
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "gpu_train_check.py"), "--steps", "2",
                           "--batch-size", "2", "--device", "cpu", "--workers", "0", "--warmup", "1", "--quiet",
                           "--data", str(data), "--json", str(out)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode in (0, 1), proc.stderr[-2000:]
    report = json.loads(out.read_text())
    assert [r["steps"] for r in report["runs"]] == [2, 2]
    assert all(r["pairs_per_s"] > 0 and r["probe_loss_before"] > 0 for r in report["runs"])
    assert proc.returncode == (0 if all(r["loss_fell"] for r in report["runs"]) else 1)
    assert "AMP on / off speed ratio" in proc.stdout
    # the same seed and data: the two float32 CPU runs compute the same losses
    assert report["runs"][0]["probe_loss_after"] == report["runs"][1]["probe_loss_after"]
