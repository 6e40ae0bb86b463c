"""The point-wise correlation branch (``ModelConfig.pointwise_correlation``): what it computes,
checked against a loop written from its definition; its zero start at either join
(``pointwise_join``); fine-tuning a checkpoint without it; and the deploy paths, which run it
like eager PyTorch."""

import numpy as np
import pytest
import torch

from hift.errors import CheckpointError
from hift.io.checkpoint import save_checkpoint
from hift.models.config import ModelConfig
from hift.models.correlation import PointwiseCorrelation
from hift.models.hift import build_model
from hift.training.init_weights import load_initial_weights

SMALL = dict(backbone="nanotrack_v3_mobilenet", backbone_pretrained=False, backbone_adjust_channels=32,
             d_model=32, num_heads=4, feedforward_dim=64, head_groups=8, modulation_layout="fixed")


def _pointwise_by_loops(search, template, centre_weight, project_weight, project_bias):
    """The branch from its definition, with BN as identity: map k at search cell (y, x) is template
    cell k's dot product with it over sqrt(C); a 2 x 2 per-map filter; ReLU; the window of the
    depth-wise correlation's output (i, j) is centred on filter output (i + Hz/2 - 1, j + Wz/2 - 1)."""
    channels, template_height, template_width = template.shape
    _, search_height, search_width = search.shape
    cells = template_height * template_width
    maps = np.zeros((cells, search_height, search_width))
    for k in range(cells):
        ty, tx = divmod(k, template_width)
        for y in range(search_height):
            for x in range(search_width):
                maps[k, y, x] = np.dot(template[:, ty, tx], search[:, y, x]) / np.sqrt(channels)
    height, width = search_height - template_height + 1, search_width - template_width + 1
    out = np.zeros((project_weight.shape[0], height, width))
    for i in range(height):
        for j in range(width):
            y, x = i + template_height // 2 - 1, j + template_width // 2 - 1
            centred = np.maximum(0.0, (maps[:, y:y + 2, x:x + 2] * centre_weight).sum(axis=(1, 2)))
            out[:, i, j] = project_weight @ centred + project_bias
    return out


def test_the_branch_computes_its_definition():
    torch.manual_seed(0)
    branch = PointwiseCorrelation(template_cells=16, out_channels=5).eval()  # BN with fresh statistics: identity
    with torch.no_grad():
        branch.centre[0].weight.normal_()
        branch.project.weight.normal_()
        branch.project.bias.normal_()
    search, template = torch.randn(1, 3, 9, 8), torch.randn(1, 3, 4, 4)
    with torch.no_grad():
        got = branch(search, template)[0].numpy()
        want = _pointwise_by_loops(search[0].double().numpy(), template[0].double().numpy(),
                                   branch.centre[0].weight[:, 0].double().numpy(),
                                   branch.project.weight[:, :, 0, 0].double().numpy(),
                                   branch.project.bias.double().numpy())
    assert got.shape == (5, 6, 5)  # the depth-wise correlation's size
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_a_search_cell_moves_the_output_cell_whose_window_it_centres():
    """A change at one search cell reaches only the 2 x 2 outputs whose filter covers it."""
    torch.manual_seed(1)
    branch = PointwiseCorrelation(template_cells=16, out_channels=2).eval()
    with torch.no_grad():
        branch.project.weight.fill_(1.0)
        branch.centre[0].weight.fill_(0.25)
    template = torch.rand(1, 3, 4, 4) + 0.5
    search = torch.rand(1, 3, 11, 11) + 0.5
    bumped = search.clone()
    bumped[0, :, 5, 5] += 3.0  # the centre of the window of output (4, 4): 4 + 4/2 - 1 = 5 and 5 + 1
    with torch.no_grad():
        change = (branch(bumped, template) - branch(search, template)).abs()[0, 0]
    assert set(map(tuple, torch.nonzero(change > 1e-6).tolist())) == {(3, 3), (3, 4), (4, 3), (4, 4)}


@pytest.mark.parametrize("join", ["correlation", "features"])
def test_the_branch_starts_at_zero_so_the_network_is_unchanged(join):
    torch.manual_seed(2)
    without = build_model(ModelConfig(**SMALL)).eval()
    with_branch = build_model(ModelConfig(**SMALL, pointwise_correlation=True, pointwise_join=join)).eval()
    assert with_branch.pointwise_low.centre[0].weight.shape[0] == 64  # the 8 x 8 template map's cells
    state = dict(with_branch.state_dict())
    state.update(without.state_dict())
    with_branch.load_state_dict(state)
    template, search = torch.rand(2, 3, 127, 127) * 255, torch.rand(2, 3, 287, 287) * 255
    with torch.no_grad():
        a, b = without(template, search), with_branch(template, search)
    for name in ("cls1", "cls2", "loc"):
        assert torch.equal(a[name], b[name])


@pytest.mark.parametrize("join", ["correlation", "features"])
def test_a_checkpoint_without_the_branch_initialises_a_model_with_it(tmp_path, join):
    torch.manual_seed(3)
    trained = build_model(ModelConfig(**SMALL)).eval()
    path = tmp_path / "trained.pt"
    save_checkpoint(path, trained)
    model = build_model(ModelConfig(**SMALL, pointwise_correlation=True, pointwise_join=join))
    load_initial_weights(model, str(path))
    for key, value in trained.state_dict().items():
        assert torch.equal(model.state_dict()[key], value), key
    zero_start = model.pointwise_low.project if join == "correlation" else model.pointwise_low.scale
    assert torch.count_nonzero(zero_start.weight) == 0
    # every other missing weight is still an error: a network without the transformer
    save_checkpoint(tmp_path / "baseline.pt", build_model(ModelConfig(**SMALL, variant="baseline")))
    with pytest.raises(CheckpointError, match="missing key 'transformer"):
        load_initial_weights(build_model(ModelConfig(**SMALL, pointwise_correlation=True)), str(tmp_path / "baseline.pt"))


def test_joined_at_the_features_the_branch_bypasses_the_downsample_at_a_bn_scale():
    """``pointwise_join: features``: the downsample sees the depth-wise map alone, the branch is
    added after it, and its output has the unit scale of the BN it ends in once that BN's scale is
    1, where the depth-wise map it would join at the correlation is tens of times larger."""
    torch.manual_seed(6)
    model = build_model(ModelConfig(**SMALL, pointwise_correlation=True, pointwise_join="features"))
    plain = build_model(ModelConfig(**SMALL)).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("pointwise_low.")})
    with torch.no_grad():
        model.pointwise_low.scale.weight.fill_(1.0)
    seen = {}
    for name, network in (("branch", model), ("plain", plain)):
        network.downsample_low.register_forward_hook(lambda module, args, out, name=name: seen.__setitem__(name, (args[0], out)))
    template, search = torch.rand(2, 3, 127, 127) * 255, torch.rand(2, 3, 287, 287) * 255
    with torch.no_grad():
        model.train()(template, search)  # batch statistics: the branch's BN output is unit-scale
        branch_out = model.pointwise_low(model.extract(search)[-1], model.extract(template)[-1])
        plain.train()(template, search)
    assert torch.equal(seen["branch"][0], seen["plain"][0])  # the downsample's input: no branch in it
    assert branch_out.shape == seen["branch"][1].shape  # d_model channels on the 11 x 11 grid
    assert 0.5 < float(branch_out.std()) < 2.0
    assert float(seen["branch"][0].std()) > 5 * float(branch_out.std())


def _trained_branch(model):
    torch.manual_seed(4)
    with torch.no_grad():
        model.pointwise_low.project.weight.normal_(std=0.05)
        model.pointwise_low.centre[1].running_mean.uniform_(-0.5, 0.5)
        model.pointwise_low.centre[1].running_var.uniform_(0.5, 2.0)
        if isinstance(model.pointwise_low.scale, torch.nn.BatchNorm2d):
            model.pointwise_low.scale.weight.uniform_(0.5, 1.5)
            model.pointwise_low.scale.running_var.uniform_(0.5, 2.0)
    return model.eval()


@pytest.mark.parametrize("join", ["correlation", "features"])
@pytest.mark.parametrize("name", ["fused", "onnxruntime", "openvino"])
def test_the_deploy_backends_run_the_branch_like_eager(name, join, tmp_path, monkeypatch):
    from hift.deploy.registry import make_backend
    from hift.tracking.eager import EagerBackend

    if name != "fused":  # the backend and its package share the name
        pytest.importorskip(name, reason=f"the {name!r} package is not installed")
    monkeypatch.setenv("HIFT_CACHE_DIR", str(tmp_path))
    torch.manual_seed(5)
    model = _trained_branch(build_model(ModelConfig(**SMALL, pointwise_correlation=True, pointwise_join=join)))
    rng = np.random.default_rng(0)
    template = rng.integers(0, 256, (127, 127, 3), dtype=np.uint8)
    search = rng.integers(0, 256, (287, 287, 3), dtype=np.uint8)
    without = build_model(ModelConfig(**SMALL)).eval()
    without.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("pointwise_low.")})
    backends = (EagerBackend(model), make_backend(name, model, "cpu", threads=1), EagerBackend(without))
    for backend in backends:
        backend.set_template(backend.template(template))
    want, got, plain = (tuple(backend.predict(search))[:3] for backend in backends)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3 * float(np.abs(b).max()))
    assert max(float(np.abs(a - b).max()) for a, b in zip(want, plain)) > 1e-3  # the branch takes part
