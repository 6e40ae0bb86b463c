"""Distillation at scale (preset hift_distill_nanotrack_v3, feature_cache.rolling): every epoch
trains on new pairs, the cache holds one data epoch at a time, and ``hift train --resume`` after a
stop (even one that lost the shards being built) gives the same weights as an uninterrupted run.

The real NanoTrack v3 trunk and teacher on a few synthetic pairs (needs ../shared/peers/nanotrack_v3).
"""

import csv

import pytest
import torch

from conftest import shared_path
from hift.training.feature_cache import cached_data_epochs, drop_unread_epochs, read_again, shard_path


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """The suite shares two cores."""


def tiny_run(teacher):
    """--set items of a tiny run: 3 epochs x 4 new pairs, batch 2, shards of 2 pairs."""
    return [
        f"model.backbone_weights={teacher}", f"distillation.teacher_weights={teacher}", "batch_size=2",
        "num_workers=0", "data.samples_per_epoch=4", "epochs=3", "feature_cache.shard_pairs=2",
        "checkpoint.every_steps=0", "data.negative=0.0",
        "data.sources=[{kind: synthetic, name: synthetic, seed: 0, num_sequences: 1000, num_frames: 20, "
        "frame_range: 10, num_use: 4}]",
    ]


def train_args(out, teacher):
    args = ["train", "--config", "hift_distill_nanotrack_v3", "--out", str(out), "--threads", "1", "--quiet"]
    for item in tiny_run(teacher):
        args += ["--set", item]
    return args


def weights(out):
    return torch.load(out / "checkpoints" / "latest.pt", weights_only=False, map_location="cpu")["state_dict"]


def logged_steps(out):
    with open(out / "train_log.csv") as stream:
        return [(int(r["step"]), r["total"]) for r in csv.DictReader(stream)]


def test_a_resumed_distillation_run_ends_with_the_weights_of_an_uninterrupted_one(tmp_path, capsys):
    from hift.cli.main import main

    teacher = shared_path("peers", "nanotrack_v3") / "nanotrackv3_state_dict.pt"
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    assert main(train_args(straight, teacher)) == 0
    assert "6 steps (6 this run)" in capsys.readouterr().out
    cache = straight / "feature_cache"
    assert cached_data_epochs(cache) == [2]  # data epochs 0 and 1 were deleted once trained on

    assert main(train_args(stopped, teacher) + ["--max-steps", "3"]) == 0  # stops inside epoch 1
    assert "3 steps (3 this run)" in capsys.readouterr().out
    assert cached_data_epochs(stopped / "feature_cache") == [1]
    shard_path(stopped / "feature_cache", 1, 1).unlink()  # as if the stop came while building it
    assert main(train_args(stopped, teacher) + ["--resume", "--max-steps", "6"]) == 0
    summary = capsys.readouterr().out
    assert "6 steps (3 this run)" in summary and "12 pairs seen" in summary

    ours, reference = weights(stopped), weights(straight)
    assert ours.keys() == reference.keys()
    changed = [k for k in ours if ours[k].is_floating_point() and not torch.equal(ours[k], reference[k])]
    assert not changed, changed
    assert logged_steps(stopped) == logged_steps(straight)


def test_every_epoch_of_a_rolling_cache_holds_new_pairs(tmp_path):
    from hift.training.config import load_train_config
    from hift.training.loop import Trainer

    teacher = shared_path("peers", "nanotrack_v3") / "nanotrackv3_state_dict.pt"
    sets = tiny_run(teacher) + [f"out_dir={tmp_path}", "log.progress=false"]
    trainer = Trainer(load_train_config("hift_distill_nanotrack_v3", sets))
    assert cached_data_epochs(tmp_path / "feature_cache") == []  # nothing is built before an epoch starts
    trainer.dataset.set_epoch(0)
    first = trainer.dataset[(0, 1)]
    trainer.dataset.set_epoch(1)
    second = trainer.dataset[(1, 1)]
    assert cached_data_epochs(tmp_path / "feature_cache") == [1]
    assert not torch.equal(first["search_level2"], second["search_level2"])
    assert second["teacher_score"].shape == (1, 11, 11)


def test_the_rule_that_drops_shards(tmp_path):
    # training epoch e reads data epoch e mod P: with P = 2 of 5 epochs, data epoch 0 is read by 0, 2, 4
    assert read_again(0, 3, 2, 5) and not read_again(1, 4, 2, 5) and not read_again(0, 1, 1, 1)
    for epoch in (0, 1, 2):
        shard_path(tmp_path, epoch, 0).write_bytes(b"x")
    assert drop_unread_epochs(tmp_path, 2, 3, 3) == [0, 1]
    assert cached_data_epochs(tmp_path) == [2]
