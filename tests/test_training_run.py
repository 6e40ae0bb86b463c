"""Tiny training runs on synthetic pairs: the loss falls, resume is exact, every ablation variant
trains, and ``hift train`` works end to end (checkpoints, logs, validation, --resume)."""

import csv

import numpy as np
import pytest
import torch

from hift.errors import ConfigError
from hift.training.config import load_train_config
from hift.training.loop import Trainer

# One pair per step, no workers, no validation or checkpoints unless a test asks for them.
BASE = ["batch_size=1", "num_workers=0", "validation.enabled=false", "checkpoint.every_steps=0",
        "checkpoint.keep_epochs=false", "log.progress=false", "log.tensorboard=false", "data.negative=0.0"]


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """Heavy tests run on one thread: the suite shares two cores."""


def make_config(tmp_path, *sets):
    return load_train_config("cpu_smoke", BASE + [f"out_dir={tmp_path}"] + list(sets))


class SamePairs(torch.utils.data.Dataset):
    """The pairs of epoch 0 in every epoch, so that a few steps can overfit them."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, item):
        return self.dataset[(0, item[1])]


def test_tiny_run_loss_falls_clearly(tmp_path):
    # One fixed pair, 15 steps at the published peak learning rate 0.01, the last regression
    # convolution at 0.1 x (cpu_smoke; at 1 x its codes go past the +-0.99 clip in one step and
    # the IoU term stays at 1, see ScheduleConfig.box_output_lr_multiplier).
    from hift.data.pairs import build_pair_dataset

    config = make_config(tmp_path, "data.samples_per_epoch=1", "epochs=40", "schedule.warmup_epochs=0",
                         "schedule.backbone_train_epoch=100", "schedule.start_lr=0.01", "schedule.end_lr=0.01")
    trainer = Trainer(config, dataset=SamePairs(build_pair_dataset(config.data)))
    trainer.train(max_steps=15)
    history = trainer.history
    first, last = history[0], history[-3:]
    mean = lambda key: float(np.mean([h[key] for h in last]))
    trace = [round(h["total"], 3) for h in history]
    assert all(np.isfinite(h["total"]) for h in history), trace
    assert mean("total") < 0.8 * first["total"], trace
    assert mean("cls1") < 0.3 * first["cls1"], trace
    assert mean("cls2") < 0.7 * first["cls2"], trace
    ious = [h["iou"] for h in history]
    assert min(ious[-5:]) < ious[0] - 0.05 and max(ious) < 0.99, ious  # the regression branch trains


def test_resume_mid_epoch_continues_exactly(tmp_path):
    # 3 steps per epoch; the checkpoint is taken after step 2 (mid-epoch), the next epoch warms the
    # learning rate up, unfreezes backbone layers 3-5 and resets the momentum: all must replay exactly.
    sets = ["data.samples_per_epoch=3", "epochs=3", "schedule.warmup_epochs=2", "schedule.backbone_train_epoch=1",
            "model.dropout=0.1"]
    saved = tmp_path / "mid.pt"

    def save_at_two(trainer, losses):
        if trainer.step == 2:
            trainer.save_checkpoint(saved)

    straight = Trainer(make_config(tmp_path / "a", *sets), on_step=save_at_two)
    straight.train(max_steps=4)
    resumed = Trainer(make_config(tmp_path / "b", *sets))
    resumed.resume(saved)
    assert (resumed.step, resumed.epoch, resumed.batch_in_epoch) == (2, 0, 2)
    resumed.train(max_steps=4)
    expected = [h["total"] for h in straight.history[2:]]
    got = [h["total"] for h in resumed.history]
    assert len(got) == 2
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
    for (name, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6, msg=name)


@pytest.mark.parametrize("variant", ["baseline", "ot", "ft", "hft_pe", "hft_rl", "hift"])
def test_every_ablation_variant_trains_one_step(tmp_path, variant):
    label = ["data.cls2_label=rectangle"] if variant == "hft_rl" else []  # the variant's label, stated
    config = make_config(tmp_path, f"model.variant={variant}", "data.samples_per_epoch=1", "epochs=1", *label)
    trainer = Trainer(config)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.train(max_steps=1)
    assert np.isfinite(trainer.history[0]["total"])
    changed = [k for k, v in trainer.model.state_dict().items() if v.is_floating_point() and not torch.equal(v, before[k])]
    assert any(k.startswith("head.") for k in changed)
    assert not any(k.startswith("backbone.layer1.") for k in changed)  # frozen, BatchNorm statistics too
    pair = trainer.dataset[(0, 0)]
    is_rectangle = set(np.unique(pair["cls2_target"])) <= {0.0, 1.0}
    assert is_rectangle == (variant == "hft_rl")


def test_a_label_variant_without_its_label_is_refused_in_one_line(tmp_path):
    """``hft_rl`` names the rectangle label: a config that sets another is refused, not overridden."""
    with pytest.raises(ConfigError, match="hft_rl is HiFT trained with the rectangle label.*not circular"):
        make_config(tmp_path, "model.variant=hft_rl")
    assert make_config(tmp_path, "model.variant=hft_rl", "data.cls2_label=rectangle").data.cls2_label == "rectangle"


def test_hift_train_command_end_to_end(tmp_path, capsys):
    from hift.cli.main import main
    from hift.io.checkpoint import load_model

    out = tmp_path / "run"
    args = ["train", "--config", "cpu_smoke", "--out", str(out), "--threads", "1", "--no-progress",
            "--set", "batch_size=2", "--set", "data.samples_per_epoch=4", "--set", "validation.frames=6",
            "--set", "validation.sequences=1"]
    assert main(args + ["--max-steps", "2"]) == 0
    summary = capsys.readouterr().out
    assert "hift train: 2 steps" in summary and "best val AUC" in summary
    for name in ("latest.pt", "epoch_001.pt", "best.pt"):
        assert (out / "checkpoints" / name).is_file()
    model = load_model(out / "checkpoints" / "best.pt")  # a self-describing model file
    assert model.config.modulation_layout == "fixed"
    with open(out / "validation.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1 and 0.0 <= float(rows[0]["success_auc"]) <= 1.0

    assert main(args + ["--max-steps", "3", "--resume"]) == 0
    assert "hift train: 3 steps (1 this run)" in capsys.readouterr().out
    with open(out / "train_log.csv") as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == [1, 2, 3]

    assert main(args + ["--set", "schedule.warmupepochs=1"]) == 2  # unknown key: one-line error, exit 2
    assert "unknown key 'warmupepochs'" in capsys.readouterr().err


def test_validation_on_a_sequence_folder(tmp_path):
    from hift.data.synthetic import write_synthetic_set
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model
    from hift.training.config import ValidationConfig
    from hift.training.loop import SequenceValidator

    write_synthetic_set(tmp_path / "val", count=2, num_frames=4, size=(120, 160))
    validator = SequenceValidator(ValidationConfig(root="val", sequences=1, frames=3), base_dir=tmp_path)
    (name, frames, gt), = validator.sequences()
    assert name == "synthetic_000" and gt.shape == (3, 4)
    auc = validator(build_model(ModelConfig(modulation_layout="fixed")), torch.device("cpu"))
    assert 0.0 <= auc <= 20 / 21
