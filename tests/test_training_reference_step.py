"""One training step of our Trainer against one step of the published training code.

``shared/reference/train_step_f64.npz`` (see ``train_step_f64.md`` there) holds, for a fixed batch
of 4 pairs and the released-layout weights, what the published code computed in one iteration in
float64 at epoch 0 (backbone frozen) and epoch 10 (layers 3-5 trained), with dropout off and with
recorded dropout masks. Here the paper preset (with the ``published`` modulation layout the weights
need) builds our Trainer with ``dtype=float64``, which takes that batch through its own loop: the
schedule for the epoch sets the trainable layers, BatchNorm modes and learning rates; the loss, box
decoding, clipping and SGD step are ours. Compared, within 1e-10 relative (of each tensor's largest
entry): head outputs, the loss terms, the decoded predicted and target boxes, the gradient norm of
every tensor by released name before and after clipping (the conv biases in front of training-mode
BatchNorm, mathematically zero, within 1e-12 absolute), the total norm and clip coefficient, the
learning rates, and parameters and BatchNorm buffers after the step. Each case runs on 1 and on 2
threads. float64 leaves no float32 rounding to argue about: the file's own 1- and 2-thread runs
agree to 6e-15, and a float32 run on another CPU can move per-tensor norms by 1e-3 (ReLU inputs
within float32 rounding of 0, ``cross_attn.gamma``'s cancelling sum), so per-tensor gradients are
judged in float64 only.

The float32 step is a smoke test against ``train_step.npz`` (the published float32 run), with the
bounds that ``train_step_f64.md`` measures for float32 against float64: losses 1e-6, heads 1e-5,
parameters after the step 1e-6, BatchNorm buffers after the step 1e-6 of each tensor's largest
entry, total norm and clip coefficient 1e-4 relative.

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
from hift.training.loss import decode_pair

from conftest import shared_path

CASES = {"frozen": 0, "unfrozen": 10, "frozen_dropout": 0, "unfrozen_dropout": 10}
DROPOUT_SITES = 17
ZERO_GRADIENT_BIASES = {f"backbone.layer{k}.0.bias" for k in (3, 4, 5)}
REFERENCE_FILES = {"float64": "train_step_f64.npz", "float32": "train_step.npz"}
F64_REL = 1e-10  # relative to the reference tensor's largest entry
F64_ZERO_ABS = 1e-12  # the mathematically zero bias gradients


@pytest.fixture(scope="module", params=list(REFERENCE_FILES))
def reference(request):
    """(dtype name, the reference file of that precision as a dict)."""
    return request.param, dict(np.load(shared_path("reference", REFERENCE_FILES[request.param])))


class ReferenceBatch(torch.utils.data.Dataset):
    """The stored batch as a dataset of 4 pairs under our key names (labels keep their float64)."""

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
    CPU dropout scales (mask x (1 / (1 - p)) in the input's type, then times the input);
    ``masks=None`` makes dropout the identity. Checks the number of calls and each mask's shape."""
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
        scale = torch.tensor(1.0 / (1.0 - p), dtype=input.dtype)
        return input * (mask.to(input.dtype) * scale)

    torch.nn.functional.dropout = dropout
    try:
        yield calls
    finally:
        torch.nn.functional.dropout = original
    assert len(calls) == DROPOUT_SITES, f"{len(calls)} dropout calls, the published forward makes {DROPOUT_SITES}"


@contextlib.contextmanager
def recorded_clipping(record):
    """``clip_grad_norm_`` as torch does it, recording each gradient's norm before clipping (by
    parameter id) and the total norm it returns."""
    original = torch.nn.utils.clip_grad_norm_

    def clip(parameters, max_norm, *args, **kwargs):
        parameters = list(parameters)
        record["before"] = {id(p): float(p.grad.norm()) for p in parameters if p.grad is not None}
        record["total"] = original(parameters, max_norm, *args, **kwargs)
        return record["total"]

    torch.nn.utils.clip_grad_norm_ = clip
    try:
        yield record
    finally:
        torch.nn.utils.clip_grad_norm_ = original


def reference_trainer(case, dtype, ref, tmp_path):
    weights = shared_path("reference", "official_layout_weights.pth")
    config = load_train_config("hift_alexnet_paper", [
        "model.modulation_layout=published", f"init_weights={weights}", "batch_size=4", "chunk_pairs=0",
        "num_workers=0", "device=cpu", "amp=false", "validation.enabled=false", "checkpoint.every_steps=0",
        "checkpoint.keep_epochs=false", "log.progress=false", "log.tensorboard=false", f"dtype={dtype}",
        f"out_dir={tmp_path}"])
    trainer = Trainer(config, dataset=ReferenceBatch(ref))
    trainer.epoch = CASES[case]
    return trainer


def run_reference_step(ref, case, dtype, tmp_path):
    """Our Trainer's first step at the case's epoch on the reference batch; returns what to compare."""
    trainer = reference_trainer(case, dtype, ref, tmp_path)
    heads = {}
    trainer.model.head.register_forward_hook(
        lambda _m, _i, out: heads.update({k: v.detach().clone() for k, v in out.items()}))
    masks = stored_masks(ref, case) if case.endswith("_dropout") else None
    clipping = {}
    with injected_dropout(masks), recorded_clipping(clipping):
        trainer.train(max_steps=1)
    released_params = ours_to_released(dict(trainer.model.named_parameters()))
    return {
        "trainer": trainer,
        "losses": trainer.history[0],
        "heads": heads,
        "grads": {k: p.grad for k, p in released_params.items() if p.grad is not None},
        "before_clip": {k: clipping["before"][id(p)] for k, p in released_params.items() if id(p) in clipping["before"]},
        "total_norm": clipping["total"],
        "state": ours_to_released(trainer.model.state_dict()),
    }


def assert_close_to(ours, expected, rel, name):
    """|ours - expected| <= rel x max|expected| elementwise (the reference notes' "rel")."""
    expected = np.asarray(expected)
    ours = np.asarray(ours)
    assert ours.shape == expected.shape, (name, ours.shape, expected.shape)
    np.testing.assert_allclose(ours, expected, rtol=0, atol=rel * np.abs(expected).max(), err_msg=name)


def our_losses(result):
    losses = result["losses"]
    return {"cls_loss1": losses["cls1"], "cls_loss2": losses["cls2"], "loc_loss": losses["iou"],
            "cls_loss": losses["cls1"] + losses["cls2"], "total_loss": losses["total"]}


def decoded_boxes(result, ref):
    """Our training decode of the captured prediction and of the stored target, as (B, cells, 4)
    in (sample, row, column) order like the reference's ``pred_boxes`` / ``target_boxes``."""
    loc = result["heads"]["loc"]
    target = torch.from_numpy(ref["labelxff"])
    predicted, target_boxes = decode_pair(loc, target, result["trainer"].loss_semantics.loc_decode)
    as_rows = lambda boxes: boxes.permute(0, 2, 3, 1).reshape(boxes.shape[0], -1, 4).numpy()  # noqa: E731
    return as_rows(predicted), as_rows(target_boxes)


def check_learning_rates(result, ref, case):
    groups = {g["name"]: g["lr"] for g in result["trainer"].optimizer.param_groups}
    backbone_lr, grader_lr = ref[f"{case}/lr_per_group"]
    assert groups["head"] == pytest.approx(grader_lr, rel=1e-12)
    assert groups["box_output"] == pytest.approx(grader_lr, rel=1e-12)
    assert groups["backbone"] == pytest.approx(backbone_lr, rel=1e-12)


def check_state_after_step(result, ref, case, bounds):
    """Parameters and BatchNorm buffers after the step; ``bounds`` maps ``param_after`` and
    ``buffer_after`` to (bound, relative): relative bounds are of each tensor's largest entry,
    the others absolute. Integer buffers exactly."""
    state = result["state"]
    compared = 0
    for key in ref:
        for kind, (bound, relative) in bounds.items():
            prefix = f"{case}/{kind}/"
            if not key.startswith(prefix):
                continue
            name = key[len(prefix):]
            ours_value = state[name].numpy()
            compared += 1
            if ours_value.dtype.kind in "iu":
                assert int(ours_value) == int(ref[key]), name
            elif relative:
                assert_close_to(ours_value, ref[key], bound, name)
            else:
                np.testing.assert_allclose(ours_value, ref[key], rtol=0, atol=bound, err_msg=name)
    assert compared > 10


def check_gradient_norms(result, ref, case):
    """float64: every tensor's gradient norm before and after clipping, and the stored raw gradients."""
    names = [str(n) for n in ref[f"{case}/grad_norm_names"]]
    assert sorted(result["grads"]) == sorted(names), "parameters with a gradient differ"
    assert sorted(result["before_clip"]) == sorted(names)
    after = {k: float(g.norm()) for k, g in result["grads"].items()}
    for name, before_ref, after_ref in zip(names, ref[f"{case}/grad_norm_values"],
                                           ref[f"{case}/grad_norm_values_after_clip"]):
        if name in ZERO_GRADIENT_BIASES:  # rounding noise of a mathematically zero gradient
            assert after[name] < F64_ZERO_ABS and result["before_clip"][name] < F64_ZERO_ABS, name
            assert after_ref < F64_ZERO_ABS and before_ref < F64_ZERO_ABS, name
            continue
        assert result["before_clip"][name] == pytest.approx(before_ref, rel=F64_REL, abs=0), name
        assert after[name] == pytest.approx(after_ref, rel=F64_REL, abs=0), name
    coef = float(ref[f"{case}/clip_coef"])
    for key in ref:
        if key.startswith(f"{case}/grad_raw/"):
            name = key.split("/", 2)[2]
            before = result["grads"][name].numpy() / coef
            if name in ZERO_GRADIENT_BIASES:
                assert np.abs(before).max() < F64_ZERO_ABS and np.abs(ref[key]).max() < F64_ZERO_ABS, name
            else:
                assert_close_to(before, ref[key], F64_REL, name)


def check_float64_step(result, ref, case):
    for name in ("loc", "cls1", "cls2"):
        assert result["heads"][name].dtype == torch.float64
        assert_close_to(result["heads"][name].numpy(), ref[f"{case}/head_{name}"], F64_REL, f"head {name}")
    for name, value in our_losses(result).items():
        assert value == pytest.approx(float(ref[f"{case}/loss/{name}"]), rel=F64_REL, abs=0), name
    predicted, target = decoded_boxes(result, ref)
    assert_close_to(predicted, ref[f"{case}/pred_boxes"], F64_REL, "predicted boxes")
    assert_close_to(target, ref[f"{case}/target_boxes"], F64_REL, "target boxes")
    total = float(ref[f"{case}/grad_total_norm"])
    assert float(result["total_norm"]) == pytest.approx(total, rel=F64_REL, abs=0)
    assert result["losses"]["grad_norm"] == pytest.approx(total, rel=F64_REL, abs=0)
    coef = 10.0 / (result["losses"]["grad_norm"] + 1e-6)
    assert coef == pytest.approx(float(ref[f"{case}/clip_coef"]), rel=F64_REL, abs=0)
    check_gradient_norms(result, ref, case)
    check_learning_rates(result, ref, case)
    check_state_after_step(result, ref, case, {"param_after": (F64_REL, True), "buffer_after": (F64_REL, True)})
    assert all(p.dtype == torch.float64 for p in result["trainer"].model.parameters())


def check_float32_smoke(result, ref, case):
    for name in ("loc", "cls1", "cls2"):
        np.testing.assert_allclose(result["heads"][name].numpy(), ref[f"{case}/head_{name}"], rtol=0, atol=1e-5,
                                   err_msg=f"head {name}")
    for name, value in our_losses(result).items():
        assert value == pytest.approx(float(ref[f"{case}/loss/{name}"]), abs=1e-6), name
    total = float(ref[f"{case}/grad_total_norm"])
    assert result["losses"]["grad_norm"] == pytest.approx(total, rel=1e-4)
    assert 10.0 / (result["losses"]["grad_norm"] + 1e-6) == pytest.approx(float(ref[f"{case}/clip_coef"]), rel=1e-4)
    assert sorted(result["grads"]) == sorted(str(n) for n in ref[f"{case}/grad_norm_names"])
    check_learning_rates(result, ref, case)
    # parameters 1e-6 absolute; running statistics (up to ~34) 1e-6 of their largest entry, as
    # train_step_f64.md measures float32 runs (3.4e-7 relative) on several CPUs
    check_state_after_step(result, ref, case, {"param_after": (1e-6, False), "buffer_after": (1e-6, True)})


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("case", list(CASES))
def test_training_step_matches_published_code(reference, case, threads, tmp_path):
    dtype, ref = reference
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        result = run_reference_step(ref, case, dtype, tmp_path)
    finally:
        torch.set_num_threads(previous)
    if dtype == "float64":
        check_float64_step(result, ref, case)
    else:
        check_float32_smoke(result, ref, case)


def test_reference_names_map_to_our_parameters(reference):
    """Every released name the reference uses is one of our parameters (renaming is exact)."""
    _dtype, ref = reference
    names = {str(n) for n in ref["unfrozen/grad_norm_names"]}
    ours = set(released_to_ours({n: None for n in names}))
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    assert ours <= set(dict(build_model(ModelConfig()).named_parameters()))
