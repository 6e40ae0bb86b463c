"""One training step of our Trainer against one step of the published training code.

``shared/reference/train_step.npz`` (see ``train_step.md`` there) holds, for a fixed batch of 4
pairs and the released-layout weights, what the published code computed in one iteration at
epoch 0 (backbone frozen) and epoch 10 (layers 3-5 trained), with dropout off and with recorded
dropout masks. Here the paper preset (with the ``published`` modulation layout the weights need)
builds our Trainer, which takes that batch through its own loop: the schedule for the epoch sets
the trainable layers, BatchNorm modes and learning rates, the loss, clipping and SGD step are
ours. Compared: head outputs (1e-5), the loss terms (1e-6), per-tensor gradient norms by released
name before and after clipping (1e-5 relative; the conv biases in front of training-mode
BatchNorm, mathematically zero, with an absolute bound), the total norm and clip coefficient,
the learning rates, and parameters and BatchNorm buffers after the step (1e-6). Each case runs
on 1 and on 2 threads.

The reference was recorded on 1 thread. In ``unfrozen`` one input of the classification tower's
last ReLU is 3.7e-10: with 2 threads the forward's rounding (1e-8 there) moves it across 0, the
unit passes its gradient in one run and not in the other, and the GroupNorm before it gets a
gradient 1e-4 relative off (the published code shows the same: its own 2-thread run moved
``grader.convcls.7.*`` 7x more than any other parameter). That is a discontinuity, not rounding:
when a ReLU input lies within 1e-6 of 0 and the thread count is not the reference's, the per-tensor
gradient norms are held to 1e-4 instead of 1e-5; everything else keeps its bound.

Dropout masks are injected by :func:`injected_dropout`, which stands in for
``torch.nn.functional.dropout`` (called by ``nn.Dropout`` and inside ``nn.MultiheadAttention``)
during the step and hands out the stored masks in call order; the training code knows nothing of it.
"""

import contextlib

import numpy as np
import pytest
import torch

from hift.models.layout import ours_to_released, released_to_ours
from hift.training.config import load_train_config
from hift.training.loop import Trainer

from conftest import shared_path

CASES = {"frozen": 0, "unfrozen": 10, "frozen_dropout": 0, "unfrozen_dropout": 10}
DROPOUT_SITES = 17
ZERO_GRADIENT_BIASES = {f"backbone.layer{k}.0.bias" for k in (3, 4, 5)}


@pytest.fixture(scope="module")
def reference():
    return dict(np.load(shared_path("reference", "train_step.npz")))


class ReferenceBatch(torch.utils.data.Dataset):
    """The stored batch as a dataset of 4 pairs under our key names (labels keep float64)."""

    def __init__(self, ref):
        self.items = {"template": ref["template"], "search": ref["search"], "cls1_label": ref["label_cls1"],
                      "loc_target": ref["labelxff"], "cls2_target": ref["labelcls2"], "loc_weight": ref["weightxff"]}

    def __len__(self):
        return 4

    def __getitem__(self, item):
        _epoch, index = item
        return {k: v[index] for k, v in self.items.items()}


def stored_masks(ref, case):
    masks = []
    for index in range(DROPOUT_SITES):
        shape = tuple(ref[f"{case}/dropout_mask/{index:02d}_shape"])
        bits = np.unpackbits(ref[f"{case}/dropout_mask/{index:02d}_packed"], count=int(np.prod(shape)))
        masks.append(torch.from_numpy(bits.reshape(shape).astype(np.float32)))
    return masks


@contextlib.contextmanager
def injected_dropout(masks):
    """Every dropout call in training takes the next of ``masks`` (kept = 1), scaled as PyTorch's
    CPU dropout scales (mask x float32(1 / (1 - p)), then times the input); ``masks=None`` makes
    dropout the identity. Checks the number of calls and each mask's shape."""
    original = torch.nn.functional.dropout
    calls = []

    def dropout(input, p=0.5, training=True, inplace=False):
        if not training or p == 0:
            return input
        calls.append(tuple(input.shape))
        if masks is None:
            return input
        mask = masks[len(calls) - 1]
        assert tuple(mask.shape) == tuple(input.shape), (len(calls) - 1, mask.shape, input.shape)
        scale = torch.tensor(1.0 / (1.0 - p), dtype=torch.float32)
        return input * (mask.to(input.dtype) * scale.to(input.dtype))

    torch.nn.functional.dropout = dropout
    try:
        yield calls
    finally:
        torch.nn.functional.dropout = original
    assert len(calls) == DROPOUT_SITES, f"{len(calls)} dropout calls, the published forward makes {DROPOUT_SITES}"


def run_reference_step(ref, case, tmp_path):
    """Our Trainer's first step at the case's epoch on the reference batch; returns what to compare."""
    weights = shared_path("reference", "official_layout_weights.pth")
    config = load_train_config("hift_alexnet_paper", [
        "model.modulation_layout=published", f"init_weights={weights}", "batch_size=4", "chunk_pairs=0",
        "num_workers=0", "device=cpu", "amp=false", "validation.enabled=false", "checkpoint.every_steps=0",
        "checkpoint.keep_epochs=false", "log.progress=false", "log.tensorboard=false", f"out_dir={tmp_path}"])
    trainer = Trainer(config, dataset=ReferenceBatch(ref))
    trainer.epoch = CASES[case]
    heads = {}
    trainer.model.head.register_forward_hook(
        lambda _m, _i, out: heads.update({k: v.detach().clone() for k, v in out.items()}))
    nearest_zero = []  # the smallest |input| of any ReLU of the heads
    for module in trainer.model.head.modules():
        if isinstance(module, torch.nn.ReLU):
            module.register_forward_pre_hook(lambda _m, i: nearest_zero.append(float(i[0].detach().abs().min())))
    masks = stored_masks(ref, case) if case.endswith("_dropout") else None
    with injected_dropout(masks):
        trainer.train(max_steps=1)
    released_params = ours_to_released(dict(trainer.model.named_parameters()))
    return {
        "trainer": trainer,
        "losses": trainer.history[0],
        "heads": heads,
        "grads": {k: p.grad for k, p in released_params.items() if p.grad is not None},
        "state": ours_to_released(trainer.model.state_dict()),
        "relu_margin": min(nearest_zero),
    }


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("case", list(CASES))
def test_training_step_matches_published_code(reference, case, threads, tmp_path):
    ref = reference
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        result = run_reference_step(ref, case, tmp_path)
    finally:
        torch.set_num_threads(previous)

    for name in ("loc", "cls1", "cls2"):
        np.testing.assert_allclose(result["heads"][name].numpy(), ref[f"{case}/head_{name}"], rtol=0, atol=1e-5,
                                   err_msg=f"head {name}")

    losses = result["losses"]
    ours = {"cls_loss1": losses["cls1"], "cls_loss2": losses["cls2"], "loc_loss": losses["iou"],
            "cls_loss": losses["cls1"] + losses["cls2"], "total_loss": losses["total"]}
    for name, value in ours.items():
        assert value == pytest.approx(float(ref[f"{case}/loss/{name}"]), abs=1e-6), name

    total = float(ref[f"{case}/grad_total_norm"])
    coef = float(ref[f"{case}/clip_coef"])
    assert losses["grad_norm"] == pytest.approx(total, rel=1e-5)
    names = [str(n) for n in ref[f"{case}/grad_norm_names"]]
    assert sorted(result["grads"]) == sorted(names), "parameters with a gradient differ"
    after = {k: float(g.double().norm()) for k, g in result["grads"].items()}
    our_coef = 10.0 / (losses["grad_norm"] + 1e-6)
    relu_on_the_edge = threads != 1 and result["relu_margin"] < 1e-6
    norm_tolerance = 1e-4 if relu_on_the_edge else 1e-5
    assert our_coef == pytest.approx(coef, rel=1e-5)
    for name, before_ref, after_ref in zip(names, ref[f"{case}/grad_norm_values"],
                                           ref[f"{case}/grad_norm_values_after_clip"]):
        if name in ZERO_GRADIENT_BIASES:  # rounding noise of a mathematically zero gradient
            assert after[name] < 1e-6 and after_ref < 1e-6, name
            continue
        assert after[name] == pytest.approx(after_ref, rel=norm_tolerance), name
        assert after[name] / our_coef == pytest.approx(before_ref, rel=norm_tolerance), name
    for key in ref:
        if key.startswith(f"{case}/grad_raw/"):
            name = key.split("/", 2)[2]
            ours_raw = result["grads"][name].numpy() / our_coef
            if name in ZERO_GRADIENT_BIASES:
                assert np.abs(ours_raw).max() < 1e-6 and np.abs(ref[key]).max() < 1e-6, name
                continue
            # element-wise, relative to the tensor's largest entry (the norms are checked above)
            np.testing.assert_allclose(ours_raw, ref[key], rtol=0, atol=norm_tolerance * np.abs(ref[key]).max(),
                                       err_msg=name)

    groups = {g["name"]: g["lr"] for g in result["trainer"].optimizer.param_groups}
    backbone_lr, grader_lr = ref[f"{case}/lr_per_group"]
    assert groups["head"] == pytest.approx(grader_lr, rel=1e-12)
    assert groups["box_output"] == pytest.approx(grader_lr, rel=1e-12)
    assert groups["backbone"] == pytest.approx(backbone_lr, rel=1e-12)

    state = result["state"]
    for key in ref:
        for prefix in (f"{case}/param_after/", f"{case}/buffer_after/"):
            if key.startswith(prefix):
                name = key[len(prefix):]
                ours_value = state[name].numpy()
                if ours_value.dtype.kind in "iu":
                    assert int(ours_value) == int(ref[key]), name
                else:
                    np.testing.assert_allclose(ours_value, ref[key], rtol=0, atol=1e-6, err_msg=name)


def test_reference_names_map_to_our_parameters(reference):
    """Every released name the reference uses is one of our parameters (renaming is exact)."""
    names = {str(n) for n in reference["unfrozen/grad_norm_names"]}
    ours = set(released_to_ours({n: None for n in names}))
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    assert ours <= set(dict(build_model(ModelConfig()).named_parameters()))
