"""Training from a frozen-trunk feature cache (hift.training.feature_cache): the same step as
without it, reuse of data epochs, resumable builds, and clear refusals.

The trunk is NanoTrack v3's layout with random weights (no file needed) and the pairs are
synthetic, so these tests run without ../shared; the teacher's cached maps are checked where the
NanoTrack v3 file is present.
"""

import json

import pytest
import torch

from conftest import shared_path
from hift.errors import ConfigError
from hift.training.config import load_train_config
from hift.training.feature_cache import CachedPairDataset, build_feature_cache, shard_path
from hift.training.loop import Trainer

BASE = [
    "model.backbone_pretrained=false", "distillation.enabled=false", "batch_size=4", "num_workers=0",
    "data.samples_per_epoch=8", "epochs=2", "checkpoint.every_steps=0", "checkpoint.keep_epochs=false",
    "log.progress=false", "data.negative=0.0", "feature_cache.shard_pairs=4",
    "data.sources=[{kind: synthetic, name: synthetic, seed: 0, num_sequences: 4, num_frames: 20, frame_range: 10, num_use: 8}]",
]


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """The suite shares two cores."""


def make_config(tmp_path, *sets):
    return load_train_config("hift_nanotrack_v3", BASE + [f"out_dir={tmp_path}"] + list(sets))


def run(config, steps):
    torch.manual_seed(0)
    trainer = Trainer(config)
    trainer.train(max_steps=steps)
    return trainer


def test_a_cached_run_takes_the_steps_of_an_uncached_one(tmp_path):
    # float32 storage: the same pairs, labels and trunk outputs, so the same two steps
    plain = run(make_config(tmp_path / "plain"), 2)
    cached = run(make_config(tmp_path / "cached", "feature_cache.enabled=true", "feature_cache.precision=float32"), 2)
    assert (tmp_path / "cached" / "feature_cache" / "meta.json").exists()
    assert not (tmp_path / "plain" / "feature_cache").exists()
    for mine, theirs in zip(plain.history, cached.history):
        for key in ("total", "cls1", "cls2", "iou"):
            assert mine[key] == pytest.approx(theirs[key], rel=1e-5, abs=1e-6), key
    ours, reference = cached.model.state_dict(), plain.model.state_dict()
    for key in ("head.box_output.weight", "backbone.adjust.0.0.weight", "downsample_low.0.weight"):
        torch.testing.assert_close(ours[key], reference[key], rtol=1e-5, atol=1e-6)
    assert not torch.equal(ours["head.box_output.weight"], make_model_state(tmp_path)["head.box_output.weight"])


def make_model_state(tmp_path):
    from hift.models.hift import build_model

    torch.manual_seed(0)
    return build_model(make_config(tmp_path / "fresh").model).state_dict()


def test_epochs_reuse_the_cached_data_epochs(tmp_path):
    config = make_config(tmp_path, "feature_cache.enabled=true", "feature_cache.pair_epochs=1")
    trainer = Trainer(config)
    shards = sorted((tmp_path / "feature_cache").glob("epoch_*.pt"))
    assert [p.name for p in shards] == ["epoch_000_shard_0000.pt", "epoch_000_shard_0001.pt"]
    dataset = trainer.dataset
    assert isinstance(dataset, CachedPairDataset)
    first, again = dataset[(0, 5)], dataset[(1, 5)]
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert first["search_level2"].dtype == torch.float16 and first["search_level2"].shape == (96, 18, 18)
    assert first["template_level0"].shape == (40, 8, 8) and first["cls1_label"].shape == (1, 11, 11)
    trainer.train()
    assert trainer.step == 4


def test_an_interrupted_build_keeps_its_shards_and_goes_on(tmp_path):
    config = make_config(tmp_path, "feature_cache.enabled=true")
    trainer = Trainer(config)
    folder = tmp_path / "feature_cache"
    kept = shard_path(folder, 1, 0)
    before = torch.load(kept, weights_only=True)
    removed = shard_path(folder, 0, 1)
    removed.unlink()
    counts = build_feature_cache(config, config.data, trainer.dataset_source, trainer.model, None, folder,
                                 torch.device("cpu"), progress=False)
    assert (counts["built"], counts["kept"]) == (1, 3)
    after = torch.load(kept, weights_only=True)
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert removed.exists()


def test_a_cache_of_other_data_is_refused(tmp_path):
    Trainer(make_config(tmp_path, "feature_cache.enabled=true"))
    with pytest.raises(ConfigError, match="feature cache built from other data"):
        Trainer(make_config(tmp_path, "feature_cache.enabled=true", "data.seed=5"))
    # the hft_rl variant trains on the rectangle cls2 label: other pairs' labels, so another cache
    with pytest.raises(ConfigError, match="feature cache built from other data"):
        Trainer(make_config(tmp_path, "feature_cache.enabled=true", "model.variant=hft_rl", "data.cls2_label=rectangle"))
    meta = json.loads((tmp_path / "feature_cache" / "meta.json").read_text())
    assert meta["data"]["seed"] == 0 and meta["data"]["cls2_label"] == "circular"


def test_refusals_name_the_reason(tmp_path):
    with pytest.raises(ConfigError, match="train from epoch 1"):
        Trainer(make_config(tmp_path / "a", "feature_cache.enabled=true", "schedule.backbone_train_layers=[5]",
                            "schedule.backbone_train_epoch=1"))
    with pytest.raises(ConfigError, match="no separate frozen trunk"):
        Trainer(load_train_config("cpu_smoke", [f"out_dir={tmp_path / 'b'}", "feature_cache.enabled=true",
                                                "log.progress=false", "num_workers=0"]))


def test_the_teachers_maps_are_cached_as_computed(tmp_path):
    from hift.training.distill import teacher_targets

    v3 = shared_path("peers", "nanotrack_v3") / "nanotrackv3_state_dict.pt"
    config = make_config(tmp_path, "feature_cache.enabled=true", "feature_cache.precision=float32",
                         "model.backbone_pretrained=true", f"model.backbone_weights={v3}",
                         "distillation.enabled=true", f"distillation.teacher_weights={v3}", "data.samples_per_epoch=4")
    trainer = Trainer(config)
    assert trainer.distiller.shares_trunk(trainer.model.backbone.trunk)
    cached = trainer.dataset[(0, 2)]
    pair = trainer.dataset_source[(0, 2)]
    expected = teacher_targets(trainer.distiller.teacher, torch.from_numpy(pair["template"])[None],
                               torch.from_numpy(pair["search"])[None])
    torch.testing.assert_close(cached["teacher_score"], expected["score"][0], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cached["teacher_boxes"], expected["boxes"][0], rtol=1e-4, atol=1e-3)
    trainer.train(max_steps=1)
    assert trainer.history[0]["distill_box"] > 0


def test_a_rolling_cache_builds_each_data_epoch_when_it_starts_and_drops_it_after(tmp_path):
    from hift.training.feature_cache import cached_data_epochs

    seen = []
    config = make_config(tmp_path / "new", "feature_cache.enabled=true", "feature_cache.rolling=true", "epochs=3")
    trainer = Trainer(config, on_step=lambda t, losses: seen.append(cached_data_epochs(tmp_path / "new" / "feature_cache")))
    assert cached_data_epochs(tmp_path / "new" / "feature_cache") == []
    trainer.train()
    assert seen == [[0], [0], [1], [1], [2], [2]]  # one data epoch on disk at a time, a new one per epoch
    reused = Trainer(make_config(tmp_path / "reused", "feature_cache.enabled=true", "feature_cache.rolling=true",
                                 "feature_cache.pair_epochs=2", "epochs=3"))
    reused.train()
    # epoch 2 reads data epoch 0 again, so it was kept through epoch 1; data epoch 1 is dropped at epoch 2
    assert cached_data_epochs(tmp_path / "reused" / "feature_cache") == [0]
