"""Reliability of ``hift train``'s configuration and run folder: values no run can use are refused
before any work; a resume reads the run's own data from any folder and refuses another run's
checkpoint; a folder whose run stopped before its first checkpoint is reused; one run at a time
trains in a folder; a missing validation folder fails before the first step."""

import os

import pytest

from hift.cli.main import main
from hift.errors import ConfigError
from hift.training.config import check_train_config, load_train_config

SMOKE = ["--config", "cpu_smoke", "--threads", "1", "--quiet", "--set", "batch_size=2",
         "--set", "data.samples_per_epoch=8", "--set", "validation.enabled=false", "--set", "epochs=2"]


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """The suite shares two cores."""


def _error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "no error line"
    return err[-1]


@pytest.mark.parametrize("override, message", [
    ("data.negative=2", "data.negative must lie in 0..1, got 2"),
    ("data.gray=-1", "data.gray must lie in 0..1"),
    ("data.search.blur=1.5", "data.search.blur must lie in 0..1"),
    ("data.context_amount=-3", "data.context_amount must be positive"),
    ("data.search.scale=-5", "data.search.scale must not be negative"),
    ("data.max_tries=0", "data.max_tries must be at least 1"),
    ("data.samples_per_epoch=-5", "data.samples_per_epoch must not be negative"),
    ("data.sources.0.frame_range=-1", "data.sources.0.frame_range must not be negative"),
    ("data.sources.0.num_use=-2", "data.sources.0.num_use must be at least -1"),
])
def test_data_values_no_run_can_use_are_refused_by_name(override, message):
    config = load_train_config("cpu_smoke", [override])
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        check_train_config(config, "cpu_smoke with --set")


def test_the_published_data_values_and_every_preset_pass():
    from hift.cli.train_cmd import preset_names

    for name in preset_names():
        check_train_config(load_train_config(name), name)  # num_use -1 (all) and the seeds included


@pytest.mark.parametrize("override, message", [
    ("data.sources.-1.root=x", "data.sources.-1 is not an index of the list"),
    ("batch_size=abc", "cpu_smoke with --set: batch_size: expected an integer, got 'abc'"),
])
def test_set_mistakes_name_the_command_line_not_the_preset_file(override, message):
    with pytest.raises(ConfigError) as caught:
        load_train_config("cpu_smoke", [override])
    assert message in str(caught.value) and "cpu_smoke.yaml" not in str(caught.value)


def test_config_file_mistakes_say_what_the_file_is(tmp_path):
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(ConfigError, match="the config is empty"):
        load_train_config(str(empty))
    with pytest.raises(ConfigError, match="is a folder, not a YAML config file"):
        load_train_config(str(tmp_path))
    with pytest.raises(ConfigError, match="nosuch.yaml: no such config file"):
        load_train_config("nosuch.yaml")


def test_a_resume_from_another_folder_reads_the_files_the_run_started_with(tmp_path, monkeypatch, capsys):
    data = tmp_path / "project" / "data"
    data.mkdir(parents=True)
    config = tmp_path / "project" / "run.yaml"
    config.write_text("extends: cpu_smoke\nvalidation:\n  enabled: false\n  root: data\n")
    run = tmp_path / "run"
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--out", str(run), *SMOKE, "--config", str(config), "--max-steps", "1"]) == 0
    stored = (run / "config.yaml").read_text()
    assert f"root: {data}" in stored  # the relative root, taken from the config file's folder, stored absolute
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    (elsewhere / "data").mkdir()  # another folder of the same relative name must not be read
    assert main(["train", "--out", str(run), "--resume", "--quiet", "--max-steps", "2"]) == 0
    assert f"root: {data}" in (run / "config.yaml").read_text()


def test_a_checkpoint_of_another_run_is_refused_and_this_runs_files_are_kept(tmp_path, capsys):
    other, mine = tmp_path / "other", tmp_path / "mine"
    assert main(["train", "--out", str(other), *SMOKE, "--max-steps", "1"]) == 0
    assert main(["train", "--out", str(mine), *SMOKE, "--set", "data.samples_per_epoch=12", "--max-steps", "2"]) == 0
    latest = (mine / "checkpoints" / "latest.pt").read_bytes()
    log = (mine / "train_log.csv").read_text()
    capsys.readouterr()
    assert main(["train", "--out", str(mine), "--resume", str(other / "checkpoints" / "latest.pt"), "--quiet"]) == 2
    line = _error(capsys)
    assert "written by a run with another config (data.samples_per_epoch 8, this run's 12)" in line, line
    assert (mine / "checkpoints" / "latest.pt").read_bytes() == latest and (mine / "train_log.csv").read_text() == log
    # its own checkpoints resume as before
    assert main(["train", "--out", str(mine), "--resume", str(mine / "checkpoints" / "latest.pt"), "--quiet",
                 "--max-steps", "3"]) == 0


def test_a_missing_validation_folder_fails_before_the_run_writes_anything(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--out", str(run), *SMOKE, "--set", "validation.enabled=true",
                 "--set", f"validation.root={tmp_path / 'missing'}"]) == 2
    assert "missing: no such sequence folder" in _error(capsys)
    assert not (run / "config.yaml").exists() and not (run / "checkpoints").exists()


def test_a_folder_whose_run_stopped_before_its_first_checkpoint_is_reused(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    # what a run that failed in its first step leaves: its config and the log's header, no checkpoint
    (run / "config.yaml").write_text("epochs: 2\n")
    (run / "train_log.csv").write_text("step,epoch,loss\n")
    assert main(["train", "--out", str(run), *SMOKE, "--max-steps", "1"]) == 0
    assert "stopped before its first checkpoint (config.yaml, train_log.csv); a new run replaces it" in \
        capsys.readouterr().err
    assert (run / "checkpoints" / "latest.pt").is_file() and "cpu_smoke" not in (run / "config.yaml").read_text()
    assert main(["train", "--out", str(run), *SMOKE, "--max-steps", "1"]) == 2  # now it holds a run
    assert "holds a training run" in _error(capsys)


def test_a_second_run_into_a_folder_in_use_is_refused(tmp_path, capsys):
    from hift.cli.train_cmd import _hold_run_folder

    run = tmp_path / "run"
    lock = _hold_run_folder(run, create=True)  # stands for another process's run (flock is per open file)
    if lock is None:
        pytest.skip("no advisory locks on this system")
    try:
        assert main(["train", "--out", str(run), *SMOKE, "--max-steps", "1"]) == 2
        assert "another hift train is running in this folder" in _error(capsys)
        assert not (run / "config.yaml").exists()
    finally:
        os.close(lock)
    assert main(["train", "--out", str(run), *SMOKE, "--max-steps", "1"]) == 0
