"""``hift train`` into a folder that holds a run, and ``--resume``: refused without --resume,
resumed from the run's own config.yaml with named changes, longer runs allowed, other changes
refused, a finished run said to be finished, a CSV log without repeated steps, SIGTERM ending
with a resumable checkpoint, and the leftovers of a killed checkpoint write cleaned up."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from conftest import HeldRun
from hift.cli.main import main

REPO = Path(__file__).resolve().parents[1]
# two steps an epoch: 4 pairs in global batches of 2
SMOKE = ["--threads", "1", "--no-progress", "--set", "batch_size=2", "--set", "data.samples_per_epoch=4",
         "--set", "validation.enabled=false"]


@pytest.fixture
def train(capsys):
    """``hift train ARGS`` in this process: (exit code, stdout, stderr)."""
    def run(*args):
        code = main(["train", *map(str, args)])
        captured = capsys.readouterr()
        return SimpleNamespace(returncode=code, stdout=captured.out, stderr=captured.err)
    return run


def _steps(out):
    with open(out / "train_log.csv") as stream:
        return [int(row["step"]) for row in csv.DictReader(stream)]


def _error(proc):
    lines = [line for line in proc.stderr.splitlines() if line.startswith("hift: error:")]
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_a_new_run_into_an_existing_run_is_refused(tmp_path, train):
    out = tmp_path / "run"
    first = train("--config", "cpu_smoke", "--out", out, *SMOKE, "--set", "epochs=1")
    assert first.returncode == 0, first.stderr
    log, latest = (out / "train_log.csv").read_bytes(), (out / "checkpoints" / "latest.pt").read_bytes()
    again = train("--config", "cpu_smoke", "--out", out, *SMOKE, "--set", "epochs=1")
    assert again.returncode == 2
    message = _error(again)
    assert str(out) in message and "--resume" in message and "--out" in message
    assert (out / "train_log.csv").read_bytes() == log
    assert (out / "checkpoints" / "latest.pt").read_bytes() == latest
    fresh = train("--config", "cpu_smoke", "--out", out, *SMOKE, "--set", "epochs=1", "--overwrite")
    assert fresh.returncode == 0, fresh.stderr
    assert _steps(out) == [1, 2]


def test_resume_uses_the_runs_own_config_extends_epochs_and_refuses_other_changes(tmp_path, train):
    out = tmp_path / "run"
    # started with epochs=3 on the command line (the preset says 2), stopped after 2 steps
    first = train("--config", "cpu_smoke", "--out", out, *SMOKE, "--set", "epochs=3", "--max-steps", "2")
    assert first.returncode == 0, first.stderr
    # stopped by its step limit: the note says to lift the limit, since more epochs would not train
    limited = train("--out", out, "--resume")
    assert limited.returncode == 0, limited.stderr
    assert "is finished: step 2 of 2, epoch 1 of 3" in limited.stderr
    assert "--max-steps N with N > 2" in limited.stderr and "epochs=N" not in limited.stderr
    # resumed without repeating epochs=3: the run's config.yaml says it
    second = train("--out", out, "--resume", "--max-steps", "6", "--set", "log.every_steps=1")
    assert second.returncode == 0, second.stderr
    assert "config.yaml" in second.stderr and "max_steps 2 -> 6" in second.stderr
    assert "hift train: 6 steps" in second.stdout
    # a longer run than planned
    longer = train("--out", out, "--resume", "--set", "epochs=4", "--set", "max_steps=0")
    assert longer.returncode == 0, longer.stderr
    assert "epochs 3 -> 4" in longer.stderr and "hift train: 8 steps" in longer.stdout
    assert (out / "checkpoints" / "epoch_004.pt").is_file()
    assert _steps(out) == list(range(1, 9))
    # finished: says so, trains nothing
    done = train("--out", out, "--resume")
    assert done.returncode == 0, done.stderr
    assert "is finished" in done.stderr and "epochs=N" in done.stderr and "nan" not in done.stderr + done.stdout
    # a change of what the run learns is refused, naming the key
    for change in ("model.backbone=efficientnet_lite0", "batch_size=4", "schedule.start_lr=0.001"):
        refused = train("--out", out, "--resume", "--set", change)
        assert refused.returncode == 2, refused.stderr
        message = _error(refused)
        assert change.split("=")[0] in message and "--out" in message
    assert torch.load(out / "checkpoints" / "latest.pt", weights_only=True)["step"] == 8


def test_resume_drops_log_rows_of_steps_it_redoes_and_writes_an_interrupted_epoch_end(tmp_path, train):
    out = tmp_path / "run"
    first = train("--config", "cpu_smoke", "--out", out, *SMOKE, "--set", "epochs=2", "--max-steps", "2")
    assert first.returncode == 0, first.stderr
    # what a kill after steps 3-4 were logged but before their checkpoint leaves: rows past latest.pt,
    # an epoch end cut off after latest.pt (no epoch_001.pt) and a temporary file of a checkpoint write
    with open(out / "train_log.csv") as stream:
        rows = stream.read().splitlines()
    with open(out / "train_log.csv", "a") as stream:
        stream.write(rows[-1].replace("2,", "3,", 1) + "\n" + rows[-1].replace("2,", "4,", 1)[:10] + "\n")
    (out / "checkpoints" / "epoch_001.pt").unlink()
    from hift.io.atomic import _HOST

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = out / "checkpoints" / f".latest.{_HOST}-{dead}-x1y2z3ab.tmp.pt"
    stale.write_bytes(b"")
    # a config.yaml of an earlier version, whose model section named the architecture and heads' width
    import yaml

    stored = yaml.safe_load((out / "config.yaml").read_text())
    stored["model"].update(architecture="hift", head_channels=stored["model"]["d_model"])
    (out / "config.yaml").write_text(yaml.safe_dump(stored, sort_keys=False))
    resumed = train("--out", out, "--resume", "--set", "max_steps=0")
    assert resumed.returncode == 0, resumed.stderr
    assert _steps(out) == [1, 2, 3, 4]
    assert (out / "checkpoints" / "epoch_001.pt").is_file() and not stale.exists()


def test_sigterm_ends_training_with_a_resumable_checkpoint(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    # held where the run asks, after step 3 and its log row, whether to stop: SIGTERM lands there
    held = HeldRun(tmp_path / "barrier", ["train", "--config", "cpu_smoke", "--out", out, *SMOKE,
                                          "--set", "epochs=200", "--set", "checkpoint.every_steps=1000"],
                   stop_check=3, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    held.wait_held()
    proc = held.process
    assert proc.poll() is None and len(_steps(out)) >= 3
    proc.send_signal(signal.SIGTERM)
    held.release()
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    line = stderr.strip().splitlines()[-1]
    assert "interrupted by SIGTERM" in line and "--resume" in line
    step = torch.load(out / "checkpoints" / "latest.pt", weights_only=True)["step"]
    assert step == max(_steps(out)) and f"at step {step}" in line
    assert [p.name for p in (out / "checkpoints").iterdir() if p.name.startswith(".")] == []


def test_sigterm_to_the_process_group_ends_training_with_a_resumable_checkpoint(tmp_path):
    """``kill -- -PGID``, ``pkill -f`` or a scheduler signal the data-loading worker too: it dies
    of the SIGTERM, and the run still ends with its own interrupted line and a checkpoint that
    resumes, not with the DataLoader's 'worker killed by signal' error."""
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    held = HeldRun(tmp_path / "barrier", ["train", "--config", "cpu_smoke", "--out", out, *SMOKE,
                                          "--set", "num_workers=1", "--set", "epochs=200",
                                          "--set", "checkpoint.every_steps=1000"],
                   stop_check=3, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                   start_new_session=True)
    held.wait_held()
    proc = held.process
    os.killpg(proc.pid, signal.SIGTERM)
    time.sleep(0.5)  # the worker is gone before the run goes on
    held.release()
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    line = stderr.strip().splitlines()[-1]
    assert "interrupted by SIGTERM" in line and "--resume" in line, stderr
    step = torch.load(out / "checkpoints" / "latest.pt", weights_only=True)["step"]
    assert f"step {step}" in line and step >= 3
    resumed = subprocess.run([sys.executable, "-m", "hift", "train", "--out", str(out), "--resume", "--threads", "1",
                              "--no-progress", "--max-steps", str(step + 1)], env=env, capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert max(_steps(out)) == step + 1


def test_a_stop_that_cuts_a_step_keeps_the_last_checkpoint_and_says_which_step_it_holds(tmp_path, train, monkeypatch):
    """The worker's death can surface inside a step (the DataLoader raises from its SIGCHLD
    handler wherever this process is): that step's state is not whole, so nothing is saved from
    it and the line names the step the last checkpoint holds."""
    import signal as signals

    from hift.training.loop import Trainer

    real_step, calls = Trainer.train_step, []

    def cut_on_the_fourth(self, batch):
        calls.append(1)
        if len(calls) == 4:
            self.stop.signum = signals.SIGTERM
            raise RuntimeError("DataLoader worker (pid 1) is killed by signal: Terminated. ")
        return real_step(self, batch)

    monkeypatch.setattr(Trainer, "train_step", cut_on_the_fourth)
    out = tmp_path / "run"
    cut = train("--config", "cpu_smoke", "--out", out, *SMOKE, "--set", "epochs=200", "--set", "checkpoint.every_steps=2")
    assert cut.returncode == 143, cut.stderr
    line = cut.stderr.strip().splitlines()[-1]
    assert "interrupted by SIGTERM at step 3" in line and "holds step 2" in line and "--resume" in line
    assert torch.load(out / "checkpoints" / "latest.pt", weights_only=True)["step"] == 2
