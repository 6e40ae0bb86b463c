"""The paper preset's learning rates and published semantics, and the ablation presets.

- The learning rate the paper preset applies per epoch equals what the published code applied
  (``train_step.json``: ``official_lr_schedule_per_epoch``, half its printed schedule), and
  ``schedule.lr_scale=1.0`` gives the printed one; ``hift train`` logs the list before training.
- Every published semantic named in a config key has the published value in the paper preset,
  and the other value changes the arithmetic the way its documentation says.
- Each ablation preset (one per row of the paper's ablation table) trains one step.
"""

import json
import logging

import numpy as np
import pytest
import torch

from hift.training import loss as L
from hift.training.config import load_train_config
from hift.training.loop import Trainer
from hift.training.schedule import format_schedule, keep_search_pass_statistics, learning_rates

from conftest import shared_path

ABLATIONS = ["baseline", "ot", "ft", "hft_pe", "hft_rl", "hift"]
TINY = ["data.sources=[{kind: synthetic, name: synthetic, seed: 0, num_sequences: 2, num_frames: 12, frame_range: 5}]",
        "data.samples_per_epoch=2", "batch_size=2", "chunk_pairs=0", "num_workers=0", "device=cpu", "amp=false",
        "validation.enabled=false", "checkpoint.every_steps=0", "checkpoint.keep_epochs=false",
        "log.progress=false", "log.tensorboard=false"]


def test_paper_preset_applies_the_published_learning_rates():
    official = json.loads(shared_path("reference", "train_step.json").read_text())["official_lr_schedule_per_epoch"]
    config = load_train_config("hift_alexnet_paper")
    applied = learning_rates(config.schedule, config.epochs)
    assert len(applied) == len(official) == 70
    np.testing.assert_allclose(applied, [e["grader_lr"] for e in official], rtol=1e-12)
    np.testing.assert_allclose(applied * config.schedule.backbone_lr_multiplier, [e["backbone_lr"] for e in official],
                               rtol=1e-12)
    printed = load_train_config("hift_alexnet_paper", ["schedule.lr_scale=1.0"])
    np.testing.assert_allclose(learning_rates(printed.schedule, printed.epochs), [e["logged_lr"] for e in official],
                               rtol=1e-12)
    lines = format_schedule(config.schedule, config.epochs).splitlines()
    assert len(lines) == 71 and "epoch   0: head 0.0025  backbone -  (table 0.005)" in lines[1]
    assert "epoch  10: head 0.003489152924  backbone 0.0003489152924" in lines[11]


def test_paper_preset_names_each_published_semantic():
    config = load_train_config("hift_alexnet_paper")
    assert config.data.negative_labels == "published"
    assert (config.loss.cls1_pooling, config.loss.cls1_single_positive, config.loss.loc_decode) == \
        ("batch", "dropped", "replace")
    assert config.optimizer.weight_decay_after_clip is True
    assert config.backbone_bn_statistics == "both_passes"
    assert config.correlation == "exact"
    assert config.chunk_pairs == 110 and config.batch_size == 220
    assert config.chunks_per_process(2) == 1 and config.chunks_per_process(1) == 2  # 110 pairs a chunk either way


def test_cls1_semantics():
    torch.manual_seed(0)
    logits = torch.randn(2, 2, 3, 3)
    label = torch.full((2, 1, 3, 3), -1.0)
    label[0, 0, 0, 0] = 1  # the batch's one positive
    label[0, 0, 1, :] = 0
    label[1, 0, :, :2] = 0
    log_probs = torch.log_softmax(logits, 1)
    neg_batch = -log_probs[:, 0][label[:, 0] == 0].mean()
    dropped = L.cls1_loss(logits, label, L.LossSemantics(cls1_single_positive="dropped"))
    kept = L.cls1_loss(logits, label, L.LossSemantics(cls1_single_positive="kept"))
    assert float(dropped) == pytest.approx(0.5 * float(neg_batch), rel=1e-6)
    assert float(kept) == pytest.approx(0.5 * float(-log_probs[0, 1, 0, 0]) + 0.5 * float(neg_batch), rel=1e-6)
    per_sample = L.cls1_loss(logits, label, L.LossSemantics(cls1_pooling="sample", cls1_single_positive="kept"))
    neg_0 = -log_probs[0, 0][label[0, 0] == 0].mean()
    neg_1 = -log_probs[1, 0][label[1, 0] == 0].mean()
    expected = 0.5 * float(-log_probs[0, 1, 0, 0]) + 0.5 * float((neg_0 + neg_1) / 2)
    assert float(per_sample) == pytest.approx(expected, rel=1e-6)


def test_loc_decode_replace_is_not_a_clip():
    codes = torch.tensor([-1.2, -0.995, 0.5, 0.995, 1.0]).reshape(1, 5, 1, 1).repeat(1, 1, 1, 1)
    replaced = L.replace_saturated_codes(codes).flatten().tolist()
    assert replaced == pytest.approx([-0.99, -0.995, 0.5, 0.995, 0.99])
    loc = torch.full((1, 4, 2, 2), 0.995, requires_grad=True)
    with torch.no_grad():
        loc[0, 0, 0, 0] = 1.5
    replace = L.decode_boxes(loc, "replace")
    clip = L.decode_boxes(loc, "clip").detach()
    assert float(replace[0, 2, 0, 1].detach()) > float(clip[0, 2, 0, 1])  # 0.995 kept, not clipped to 0.99
    replace.sum().backward()
    assert float(loc.grad[0, 0, 0, 0]) == 0.0 and float(loc.grad[0, 1, 0, 0]) != 0.0


def _trainer(tmp_path, sets):
    return Trainer(load_train_config("hift_alexnet_paper", TINY + [f"out_dir={tmp_path}"] + sets))


def test_weight_decay_before_clipping_is_clipped_with_the_gradient(tmp_path):
    """One step each way from the same start: with the decay after clipping (published) the
    update is lr (c g + wd p), before clipping it is lr c' (g + wd p)."""
    results = {}
    for after in (True, False):
        torch.manual_seed(0)
        trainer = _trainer(tmp_path / str(after), [f"optimizer.weight_decay_after_clip={str(after).lower()}",
                                                   "optimizer.grad_clip=0.001", "optimizer.momentum=0.0"])
        start = {k: v.detach().clone() for k, v in trainer.model.named_parameters()}
        trainer.train(max_steps=1)
        results[after] = {k: start[k] - v.detach() for k, v in trainer.model.named_parameters()}
        lr = trainer.optimizer.param_groups[0]["lr"]
        step = float(torch.cat([d.flatten() for d in results[after].values()]).norm()) / lr
        if after:
            assert step > 0.002  # the decay, unclipped, on top of a gradient clipped to 0.001
        else:
            assert step == pytest.approx(0.001, rel=1e-3)  # the whole update is clipped


def test_search_pass_statistics_leave_the_template_pass_out():
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    import copy

    torch.manual_seed(0)
    template, search = torch.rand(2, 3, 127, 127) * 255, torch.rand(2, 3, 287, 287) * 255
    base = build_model(ModelConfig(modulation_layout="fixed")).train()
    stats = {}
    for mode in ("both_passes", "search_pass"):
        model = copy.deepcopy(base)
        if mode == "search_pass":
            keep_search_pass_statistics(model, 127)
        with torch.no_grad():
            model(template, search)
        stats[mode] = model.backbone.state_dict()["layer5.1.running_mean"].clone()
    fresh = copy.deepcopy(base)
    with torch.no_grad():
        fresh.backbone(search)
    assert torch.allclose(stats["search_pass"], fresh.backbone.state_dict()["layer5.1.running_mean"])
    assert not torch.allclose(stats["both_passes"], stats["search_pass"])


def test_presets_can_extend_each_other_and_unknown_keys_still_fail(tmp_path):
    from hift.errors import ConfigError

    child = tmp_path / "child.yaml"
    child.write_text("extends: hift_alexnet_paper\nschedule: {lr_scale: 1.0}\n")
    config = load_train_config(str(child))
    assert config.schedule.lr_scale == 1.0 and config.schedule.backbone_train_epoch == 10
    child.write_text("extends: hift_alexnet_paper\nschedule: {lr_scal: 1.0}\n")
    with pytest.raises(ConfigError, match="lr_scal"):
        load_train_config(str(child))


@pytest.mark.parametrize("variant", ABLATIONS)
def test_ablation_preset_trains_one_step(variant, tmp_path, one_torch_thread):
    config = load_train_config(f"hift_ablation_{variant}", TINY + [f"out_dir={tmp_path}"])
    assert config.model.variant == variant
    assert config.schedule.lr_scale == 0.5 and config.loss.loc_decode == "replace"  # the paper's training
    trainer = Trainer(config)
    start = trainer.model.head.cls2_output.weight.detach().clone()
    summary = trainer.train(max_steps=1)
    assert summary["steps"] == 1 and np.isfinite(summary["loss"])
    assert not torch.equal(start, trainer.model.head.cls2_output.weight)


def test_training_logs_the_schedule_first(tmp_path, caplog):
    """The trainer logs the applied rates before it opens the data: the paper preset without its
    datasets still shows them before it stops."""
    from hift.errors import HiftError

    with caplog.at_level(logging.INFO, logger="hift.training.loop"):
        with pytest.raises(HiftError):
            Trainer(load_train_config("hift_alexnet_paper", [f"out_dir={tmp_path}", "device=cpu"]), base_dir=tmp_path)
    text = caplog.text
    assert "learning rate per epoch (lr_scale 0.5" in text
    assert "epoch   0: head 0.0025  backbone -  (table 0.005)" in text and "epoch  69: head 5e-05" in text


def test_hift_train_dry_run_prints_the_published_applied_rates():
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    official = json.loads(shared_path("reference", "train_step.json").read_text())["official_lr_schedule_per_epoch"]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    proc = subprocess.run([sys.executable, "-m", "hift", "train", "--config", "hift_alexnet_paper", "--dry-run"],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    printed = {int(m.group(1)): (float(m.group(2)), m.group(3))
               for m in re.finditer(r"epoch +(\d+): head (\S+)  backbone (\S+)", proc.stdout)}
    assert sorted(printed) == list(range(70))
    for entry in official:
        head, backbone = printed[entry["epoch"]]
        assert head == pytest.approx(entry["grader_lr"], rel=1e-9)
        if entry["epoch"] >= 10:
            assert float(backbone) == pytest.approx(entry["backbone_lr"], rel=1e-9)
        else:
            assert backbone == "-"  # frozen: the published group is empty
