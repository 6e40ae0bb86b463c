"""Loss, schedule, config and launcher-environment checks of hift.training (fast, no training)."""

import math

import numpy as np
import pytest
import torch

from hift.errors import ConfigError, InputError
from hift.training import loss as L
from hift.training.config import ScheduleConfig, TrainConfig, apply_overrides, load_train_config
from hift.training.distributed import launch_info
from hift.training.schedule import (
    build_optimizer, learning_rates, set_backbone_trainable, set_learning_rate, set_train_mode,
    trainable_backbone_layers,
)


def _random_batch(seed=0, batch=2, grid=11):
    g = torch.Generator().manual_seed(seed)
    cls1 = torch.randn(batch, 2, grid, grid, generator=g, dtype=torch.float64)
    cls2 = torch.randn(batch, 1, grid, grid, generator=g, dtype=torch.float64)
    loc = (torch.rand(batch, 4, grid, grid, generator=g, dtype=torch.float64) * 1.9 - 0.95)
    label = torch.randint(-2, 2, (batch, 1, grid, grid), generator=g).double()
    cls2_target = torch.rand(batch, 1, grid, grid, generator=g, dtype=torch.float64)
    # targets: boxes around the grid centre, so every cell's target distances are sensible
    loc_target = torch.empty(batch, 4, grid, grid, dtype=torch.float64)
    xs = 16 * torch.arange(grid, dtype=torch.float64) + 63
    for b in range(batch):
        x1, y1, x2, y2 = 70.0 + 10 * b, 90.0, 210.0, 200.0 - 5 * b
        loc_target[b, 0] = torch.tanh((xs[None, :] - x1) / 143).expand(grid, grid)
        loc_target[b, 1] = torch.tanh((x2 - xs[None, :]) / 143).expand(grid, grid)
        loc_target[b, 2] = torch.tanh((xs[:, None] - y1) / 143).expand(grid, grid)
        loc_target[b, 3] = torch.tanh((y2 - xs[:, None]) / 143).expand(grid, grid)
    loc_weight = torch.rand(batch, 1, grid, grid, generator=g, dtype=torch.float64) * (torch.rand(batch, 1, grid, grid, generator=g) > 0.6)
    return ({"cls1": cls1, "cls2": cls2, "loc": loc},
            {"cls1_label": label, "cls2_target": cls2_target, "loc_target": loc_target, "loc_weight": loc_weight})


def _decode_cell(code, i, j):
    """One cell's box (x1, y1, x2, y2) from its 4 tanh codes, written out by hand."""
    left, right, top, bottom = (math.atanh(min(0.99, max(-0.99, float(c)))) * 143 for c in code)
    px, py = 16 * j + 63, 16 * i + 63
    return px - left, py - top, px + right, py + bottom


def _iou(a, b):
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return max(0.0, inter / (union + 1e-6)) + 1e-6  # published: + 1e-6 after the clamp


def _giou(a, b):
    a = (min(a[0], a[2]), min(a[1], a[3]), max(a[0], a[2]), max(a[1], a[3]))
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    hull = (max(a[2], b[2]) - min(a[0], b[0])) * (max(a[3], b[3]) - min(a[1], b[1]))
    return inter / union - (hull - union) / hull


def _reference_terms(outputs, batch, box="iou"):
    cls1 = outputs["cls1"].numpy()
    label = batch["cls1_label"].numpy()[:, 0]
    pos, neg = [], []
    for b, i, j in np.ndindex(label.shape):
        logits = cls1[b, :, i, j]
        log_norm = math.log(math.exp(logits[0]) + math.exp(logits[1]))
        if label[b, i, j] == 1:
            pos.append(-(logits[1] - log_norm))
        elif label[b, i, j] == 0:
            neg.append(-(logits[0] - log_norm))
    cls1_loss = 0.5 * (np.mean(pos) if pos else 0.0) + 0.5 * (np.mean(neg) if neg else 0.0)

    x = outputs["cls2"].numpy().ravel()
    t = batch["cls2_target"].numpy().ravel()
    sig = 1 / (1 + np.exp(-x))
    cls2_loss = float(np.mean(-(t * np.log(sig) + (1 - t) * np.log(1 - sig))))

    loc, target, weight = (batch_or_out.numpy() for batch_or_out in (outputs["loc"], batch["loc_target"], batch["loc_weight"]))
    num, den = 0.0, 0.0
    score = _iou if box == "iou" else _giou
    for b, i, j in np.ndindex(weight.shape[0], 11, 11):
        w = weight[b, 0, i, j]
        num += w * (1 - score(_decode_cell(loc[b, :, i, j], i, j), _decode_cell(target[b, :, i, j], i, j)))
        den += w
    box_loss = num / (den + 1e-6) if den > 0 else 0.0
    return cls1_loss, cls2_loss, box_loss


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("box", ["iou", "giou"])
def test_loss_terms_match_a_cell_by_cell_computation(seed, box):
    outputs, batch = _random_batch(seed)
    terms = L.hift_loss(outputs, batch, box_loss=box)
    cls1_ref, cls2_ref, box_ref = _reference_terms(outputs, batch, box)
    assert terms["cls1"].item() == pytest.approx(cls1_ref, rel=1e-5)
    assert terms["cls2"].item() == pytest.approx(cls2_ref, rel=1e-5)
    assert terms["iou"].item() == pytest.approx(box_ref, rel=1e-4, abs=1e-6)
    assert terms["total"].item() == pytest.approx(2.4 * box_ref + cls1_ref + cls2_ref, rel=1e-4)


def test_empty_selections_give_zero_terms_with_a_graph():
    outputs, batch = _random_batch(2)
    for value in outputs.values():
        value.requires_grad_(True)
    batch["cls1_label"] = torch.where(batch["cls1_label"] == 1, torch.zeros_like(batch["cls1_label"]), batch["cls1_label"])
    batch["loc_weight"] = torch.zeros_like(batch["loc_weight"])
    terms = L.hift_loss(outputs, batch)
    cls1_ref, _, _ = _reference_terms({k: v.detach() for k, v in outputs.items()}, batch)
    assert terms["iou"].item() == 0.0
    assert terms["cls1"].item() == pytest.approx(cls1_ref, rel=1e-6)  # only the negative half
    terms["total"].backward()
    assert outputs["loc"].grad is not None and float(outputs["loc"].grad.abs().sum()) == 0.0


@pytest.mark.parametrize("box_loss", ["iou", "giou"])
def test_loss_precision_follows_the_outputs_never_a_fixed_type(box_loss):
    """float64 outputs: every term float64 (cls1 and box decoding included); float32 outputs with
    the published float64 labels: cls1 float32, the BCE and the weighted IoU mean float64;
    float16 (AMP) outputs: every term at least float32."""
    outputs, batch = _random_batch(5)
    terms = L.hift_loss(outputs, batch, box_loss=box_loss)
    assert {k: v.dtype for k, v in terms.items()} == dict.fromkeys(terms, torch.float64)
    predicted, target = L.decode_pair(outputs["loc"], batch["loc_target"].float(), "replace")
    assert predicted.dtype == target.dtype == torch.float64
    single = L.hift_loss({k: v.float() for k, v in outputs.items()}, batch, box_loss=box_loss)
    assert single["cls1"].dtype == torch.float32
    assert single["cls2"].dtype == single["iou"].dtype == torch.float64
    assert float(single["cls1"]) == pytest.approx(float(terms["cls1"]), rel=1e-6)
    half = L.hift_loss({k: v.half() for k, v in outputs.items()}, {k: v.half() for k, v in batch.items()},
                       box_loss=box_loss)
    assert all(v.dtype == torch.float32 for v in half.values())


def test_float64_training_refuses_what_computes_in_float32():
    base = ["device=cpu", "correlation=exact", "dtype=float64"]
    assert load_train_config("cpu_smoke", base).dtype == "float64"
    with pytest.raises(ConfigError, match="dtype float64 needs correlation: exact"):
        load_train_config("cpu_smoke", ["dtype=float64", "correlation=fft"])
    with pytest.raises(ConfigError, match="feature_cache and distillation need dtype float32"):
        load_train_config("cpu_smoke", base + ["distillation.enabled=true"])
    with pytest.raises(ConfigError, match="dtype"):
        load_train_config("cpu_smoke", ["dtype=float16"])


def test_iou_of_a_perfect_prediction_is_one_and_an_inverted_box_gets_no_gradient():
    _, batch = _random_batch(3)
    weight = torch.ones_like(batch["loc_weight"])
    # published arithmetic: IoU + 1e-6 per cell, weighted mean over (sum of weights + 1e-6)
    cells = float(weight.sum())
    assert L.iou_loss(batch["loc_target"], batch["loc_target"], weight).item() == pytest.approx(-1e-6, abs=1e-7)
    inverted = (-batch["loc_target"].abs() - 0.1).requires_grad_(True)  # left + right < 0 everywhere
    loss = L.iou_loss(inverted, batch["loc_target"], weight)
    assert loss.item() == pytest.approx((1.0 - 1e-6) * cells / (cells + 1e-6), abs=1e-7)  # float64 here; the bound also holds in float32
    loss.backward()
    assert float(inverted.grad.abs().sum()) == 0.0  # an inverted box gets no gradient from 1 - IoU
    inverted.grad = None
    L.giou_loss(inverted, batch["loc_target"], weight).backward()
    assert float(inverted.grad.abs().sum()) > 0.0  # 1 - GIoU of the sorted corners does


def test_loss_on_real_targets_is_finite_and_differentiable():
    from hift.data.labels import make_targets

    rng = np.random.default_rng(0)
    targets = [make_targets([100.0, 110.0, 190.0, 170.0], rng), make_targets([40.0, 60.0, 90.0, 250.0], rng, negative=True)]
    batch = {k: torch.from_numpy(np.stack([t[k] for t in targets])) for k in targets[0]}
    outputs = {"cls1": torch.zeros(2, 2, 11, 11, requires_grad=True), "cls2": torch.zeros(2, 1, 11, 11, requires_grad=True),
               "loc": torch.full((2, 4, 11, 11), 0.2, requires_grad=True)}
    terms = L.hift_loss(outputs, batch)
    assert terms["cls1"].item() == pytest.approx(math.log(2), rel=1e-6)  # uniform logits
    assert terms["cls2"].item() == pytest.approx(math.log(2), rel=1e-6)
    assert 0.0 < terms["iou"].item() < 1.0
    terms["total"].backward()
    assert float(outputs["loc"].grad.abs().sum()) > 0


# -- schedule ---------------------------------------------------------------------------------


def test_published_learning_rates():
    rates = learning_rates(ScheduleConfig(), 70)
    assert len(rates) == 70
    np.testing.assert_allclose(rates[:5], [0.005 * 2 ** (e / 5) for e in range(5)], rtol=1e-12)
    assert rates[5] == pytest.approx(0.01) and rates[-1] == pytest.approx(1e-4)
    ratios = rates[6:] / rates[5:-1]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-9)  # log-spaced
    assert ratios[0] == pytest.approx(0.01 ** (1 / 64))


def test_backbone_freezing_and_layer_learning_rate():
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    model = build_model(ModelConfig(modulation_layout="fixed"))
    schedule = ScheduleConfig()
    optimizer = build_optimizer(model, TrainConfig().optimizer, schedule)
    in_optimizer = {id(p) for group in optimizer.param_groups for p in group["params"]}
    layers = model.backbone.stages()
    assert not any(id(p) in in_optimizer for layer in layers[:2] for p in layer.parameters())  # 1-2 never train
    assert all(id(p) in in_optimizer for layer in layers[2:] for p in layer.parameters())
    assert trainable_backbone_layers(schedule, 9) == [] and trainable_backbone_layers(schedule, 10) == [3, 4, 5]
    set_learning_rate(optimizer, 0.01)
    lrs = {group["name"]: group["lr"] for group in optimizer.param_groups}
    assert lrs == {"head": 0.01, "backbone": pytest.approx(0.001), "box_output": 0.01}
    grouped = [p for group in optimizer.param_groups for p in group["params"]]
    assert len(grouped) == len({id(p) for p in grouped})  # each parameter in one group

    for epoch in (0, 10):
        trainable = trainable_backbone_layers(schedule, epoch)
        set_backbone_trainable(model, trainable)
        set_train_mode(model, trainable)
        for index, layer in enumerate(layers, start=1):
            grads = {p.requires_grad for p in layer.parameters()}
            bn_training = {m.training for m in layer.modules() if isinstance(m, torch.nn.BatchNorm2d)}
            assert grads == {index in trainable} and bn_training == {index in trainable}, (epoch, index)
        assert model.head.training and model.downsample_high[1].training


# -- config -----------------------------------------------------------------------------------


def test_presets_load_and_unknown_keys_fail():
    for name in ("cpu_smoke", "hift_alexnet_paper", "hift_effnet_lite0_shared"):
        config = load_train_config(name)
        assert config.model.modulation_layout == "fixed"
    paper = load_train_config("hift_alexnet_paper")
    assert (paper.batch_size, paper.epochs, paper.data.samples_per_epoch) == (220, 70, 600000)
    assert [(s.name, s.frame_range) for s in paper.data.sources] == [("vid", 100), ("coco", 1), ("got10k", 50), ("ytbb", 3)]
    with pytest.raises(ConfigError, match="unknown key 'batchsize'"):
        load_train_config("cpu_smoke", ["batchsize=3"])
    with pytest.raises(ConfigError, match="schedule.*unknown key 'warmup'"):
        load_train_config("cpu_smoke", ["schedule.warmup=3"])
    with pytest.raises(ConfigError, match="expected an integer"):
        load_train_config("cpu_smoke", ["batch_size=two"])


def test_overrides_reach_nested_values_and_list_items():
    data = {"data": {"sources": [{"kind": "synthetic"}]}, "batch_size": 4}
    out = apply_overrides(data, ["batch_size=8", "data.sources.0.root=/x", "schedule.backbone_train_layers=[4, 5]"])
    assert out["batch_size"] == 8 and out["data"]["sources"][0]["root"] == "/x"
    assert out["schedule"]["backbone_train_layers"] == [4, 5] and data["batch_size"] == 4
    with pytest.raises(ConfigError):
        apply_overrides(data, ["data.sources.3.root=/x"])
    with pytest.raises(ConfigError):
        apply_overrides(data, ["novalue"])


def test_global_batch_must_split_over_processes():
    config = TrainConfig(batch_size=220)
    assert config.local_batch_size(2) == 110
    with pytest.raises(ConfigError, match="not divisible"):
        TrainConfig(batch_size=6, accumulation_steps=2).local_batch_size(2)


# -- launcher environment ------------------------------------------------------------------------


def test_launcher_environment_is_checked():
    assert launch_info({}) is None
    assert launch_info({"RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1", "MASTER_ADDR": "h", "MASTER_PORT": "1"}) == (1, 2, 1)
    with pytest.raises(InputError, match="RANK set but WORLD_SIZE, LOCAL_RANK missing"):
        launch_info({"RANK": "0"})
    with pytest.raises(InputError, match="MASTER_ADDR, MASTER_PORT not set"):
        launch_info({"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "0"})
    with pytest.raises(InputError, match="not in 0..WORLD_SIZE-1"):
        launch_info({"RANK": "2", "WORLD_SIZE": "2", "LOCAL_RANK": "0", "MASTER_ADDR": "h", "MASTER_PORT": "1"})
    with pytest.raises(InputError, match="not an integer"):
        launch_info({"RANK": "x", "WORLD_SIZE": "2", "LOCAL_RANK": "0"})


def test_a_width_the_head_groups_do_not_divide_is_refused_and_others_build():
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    with pytest.raises(ValueError, match="not divisible by head_groups 32"):
        ModelConfig(d_model=48, num_heads=4)
    # 48 channels, 16 head groups: builds (the released-layout GroupNorm takes gcd(32, 48) groups)
    model = build_model(ModelConfig(d_model=48, num_heads=4, feedforward_dim=96, head_groups=16))
    assert model.transformer.encoder_layers[0].unused_local_conv[1].num_groups == 16
