"""``hift bench``: the JSON schema, medians with min-max, the ratio to a second backend timed in
the same run, the machine, the FLOP count against an independent count, and the stage split."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from hift.deploy.bench import STAGES, bench_sequence, count_gflop_per_frame, load_bench_model, time_tracker
from hift.deploy.fuse import CONV_ALGORITHMS

SCHEMA = {"backend", "threads", "fps", "fps_spread", "stages_ms", "gflop_per_frame", "nominal_gflops", "peak_gflops",
          "roofline_ratio", "machine", "tracker_params"}


def test_bench_json_has_the_schema_and_compares_in_the_same_run(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "hift", "bench", "--backbone", "alexnet", "--frames", "4",
                           "--repeats", "2", "--threads", "2", "--backend", "fused", "--compare", "eager",
                           "--published", "--quiet",
                           "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "FPS median (min" in proc.stdout.strip().splitlines()[-1]
    assert "fused / eager =" in proc.stdout and "the published tracker" in proc.stdout
    result = json.loads(out.read_text())
    assert SCHEMA <= set(result)
    assert result["backend"] == "fused" and result["threads"] == 2 and result["tracker_params"] == "published"
    assert set(result["stages_ms"]) == set(STAGES)
    assert result["stages_ms"]["backbone"] > 0 and result["stages_ms"]["head"] > 0
    spread = result["fps_spread"]
    assert spread["min"] <= spread["median"] == result["fps"] <= spread["max"] and len(result["fps_runs"]) == 2
    compare = result["compare"]
    assert compare["backend"] == "eager" and compare["ratio"] == pytest.approx(result["fps"] / compare["fps"]["median"])
    assert result["compared"] == [compare] and "eager: " in proc.stdout
    # start-up (construction, tuning) is reported apart from the per-frame speed
    assert result["startup_s"] > 0 and compare["startup_s"] > 0 and "start-up (construction" in proc.stdout
    assert result["machine"]["cpu"] and result["machine"]["torch"] and isinstance(result["machine"]["isa"], list)
    assert result["nominal_gflops"] == pytest.approx(result["gflop_per_frame"] * result["fps"])
    assert result["roofline_ratio"] == pytest.approx(result["nominal_gflops"] / result["peak_gflops"])
    assert {e["algorithm"] for e in result["conv_algorithms"]} <= set(CONV_ALGORITHMS)


def test_gflop_count_matches_a_hand_count_of_alexnet_hift():
    from hift.models.hift import build_model

    def conv(c_in, c_out, k, side):  # 2 FLOP per multiply-add
        return 2 * c_in * c_out * k * k * side * side

    backbone = (conv(3, 96, 11, 139) + conv(96, 256, 5, 65) + conv(256, 384, 3, 30) + conv(384, 384, 3, 28)
                + conv(384, 256, 3, 26))
    correlation = 2 * (384 * 21 * 21 * 10 * 10 + 384 * 21 * 21 * 8 * 8 + 256 * 21 * 21 * 6 * 6)
    down = conv(384, 192, 3, 11) * 2 + conv(256, 192, 3, 11)
    heads = conv(192, 192, 3, 11) * 6 + conv(192, 4, 3, 11) + conv(192, 2, 3, 11) + conv(192, 1, 3, 11)
    cells, d, ff = 121, 192, 2048
    attention = 2 * (4 * cells * d * d + 2 * cells * cells * d)
    ffn = 2 * 2 * cells * d * ff
    modulation = 2 * (cells * 2 * d * d + d * 32 * 2)
    transformer = attention * 3 + ffn * 3 + modulation
    hand = (backbone + correlation + down + heads + transformer) / 1e9
    assert count_gflop_per_frame(build_model().eval()) == pytest.approx(hand, rel=0.01)


def test_bench_backbone_option_finds_the_shipped_model():
    from hift.io.checkpoint import default_weights_path

    if default_weights_path() is None:
        pytest.skip("this build ships no default model")
    model, data, description = load_bench_model(None, "nanotrack_v3_mobilenet")
    assert data is not None and "shipped default model" in description
    model, data, description = load_bench_model(None, "alexnet")
    assert data is None and "random weights" in description and "the shipped model is nanotrack_v3_mobilenet" in description


def test_bench_rejects_bad_arguments():
    proc = subprocess.run([sys.executable, "-m", "hift", "bench", "--frames", "1"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


def test_stage_times_add_up_to_the_update_time():
    from hift.deploy.registry import make_backend
    from hift.models.hift import build_model
    from hift.tracking.tracker import HiFTTracker

    model = build_model().eval()
    frames, boxes, _ = bench_sequence(4, size=(240, 320))
    tracker = HiFTTracker(backend=make_backend("eager", model, "cpu"))
    fps, stages, track = time_tracker(tracker, frames, boxes[0])
    assert set(stages) == set(STAGES)
    assert stages["crop"] > 0 and stages["backbone"] > stages["crop"]
    assert sum(stages.values()) == pytest.approx(1e3 / fps, rel=1e-6)
    assert len(track) == 3 and np.all(np.isfinite(track))


def test_every_command_lets_idle_threads_sleep_and_keeps_the_users_choice(monkeypatch):
    # idle OpenMP threads must not spin beside other processes (set before torch loads)
    from hift.cli.main import share_cpu_fairly

    monkeypatch.delitem(sys.modules, "torch")  # as in a fresh ``hift`` process
    environ = {}
    share_cpu_fairly(environ)
    assert environ == {"OMP_WAIT_POLICY": "PASSIVE"}
    for users in ({"OMP_WAIT_POLICY": "ACTIVE"}, {"GOMP_SPINCOUNT": "300000"}):
        environ = dict(users)
        share_cpu_fairly(environ)
        assert environ == users


def test_a_hift_process_sets_the_wait_policy_before_torch_loads():
    script = ("import os, sys\nfrom hift.cli.main import main\nassert 'torch' not in sys.modules\n"
              "main(['bench', '--frames', '1'])\nprint(os.environ.get('OMP_WAIT_POLICY'))")
    env = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0 and proc.stdout.strip() == "PASSIVE", proc.stderr


@pytest.mark.parametrize("extra, message", [
    (["--backbone", "alexnet"], "--backbone alexnet: the checkpoint --weights names has its own backbone"),
    (["--compare", "fused", "--backend", "fused"], "--compare fused: that is the --backend timed already"),
])
def test_bench_refuses_options_it_would_ignore(random_checkpoint, extra, message, capsys):
    from hift.cli.main import main

    assert main(["bench", "--weights", str(random_checkpoint), "--frames", "2", "--repeats", "1", *extra]) == 2
    assert message in capsys.readouterr().err


def test_bench_says_an_export_folder_is_not_what_it_times(tmp_path, capsys):
    from hift.cli.main import main

    (tmp_path / "export").mkdir()
    assert main(["bench", "--weights", str(tmp_path / "export"), "--frames", "2", "--repeats", "1"]) == 2
    assert "is a folder (an export?); hift bench times a checkpoint" in capsys.readouterr().err
