"""Shared test fixtures. Data in ../shared is optional: tests that need it skip with a reason."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

# The library finds the peers' model files and the int8 calibration frames through these
# variables only (it never looks beside the checkout); the tests point them at ../shared, also
# for the commands they run in subprocesses. A variable the caller set is kept.
SHARED_ENVIRONMENT = {
    "HIFT_NANOTRACK_DIR": SHARED / "peers" / "nanotrack_v2",
    "HIFT_NANOTRACK_V3_DIR": SHARED / "peers" / "nanotrack_v3",
    "HIFT_VITTRACK_DIR": SHARED / "peers" / "vittrack",
    "HIFT_CALIBRATION_DATA": SHARED / "data",
}
for _name, _folder in SHARED_ENVIRONMENT.items():
    if _folder.is_dir():
        os.environ.setdefault(_name, str(_folder))


def shared_path(*parts: str) -> Path:
    """Path under ../shared, or skip the test with a clear reason when it is absent."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (the shared reference/data folder beside the checkout); not present")
    return path


@pytest.fixture
def one_torch_thread():
    """Run a test with one PyTorch thread, restoring the count after."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def reference_dir() -> Path:
    return shared_path("reference")


def backends_of(model, onnx_dir):
    """(name, backend) for the eager, fused and onnxruntime backends of one model, the ONNX graphs
    written to ``onnx_dir`` (not the user's cache); skips the test when onnxruntime is absent."""
    from hift.deploy.backends import make_backend, make_onnx_backend
    from hift.tracking.tracker import HiFTTracker

    yield "eager", HiFTTracker(model, device="cpu").backend
    yield "fused", make_backend("fused", model, "cpu")
    pytest.importorskip("onnxruntime")
    yield "onnxruntime", make_onnx_backend(model, directory=onnx_dir, threads=1)


def float32_rounding(out_channels, in_channels, kernel, side, seed, convolve):
    """(largest float32 error of ``convolve(x, weight)``, that of the NCHW direct kernel) against
    float64, on a layer of these sizes with post-ReLU channels_last input."""
    import torch
    from torch.nn import functional as F

    generator = torch.Generator().manual_seed(seed)
    weight = torch.randn(out_channels, in_channels, kernel, kernel, generator=generator) * 0.02
    x = torch.relu(torch.randn(1, in_channels, side, side, generator=generator)).contiguous(memory_format=torch.channels_last)
    exact = F.conv2d(x.double(), weight.double())
    direct = (F.conv2d(x.contiguous(), weight).double() - exact).abs().max()
    return float((convolve(x, weight).double() - exact).abs().max()), float(direct)


def track_reference_sequence(tracker, frames, outputs):
    """Run ``tracker`` over the reference frames from the reference init box: (boxes, scores),
    the first entries being the init box and None, as in tracker_outputs.json."""
    tracker.init(frames[0], outputs["init_box_xywh"])
    boxes, scores = [tuple(outputs["init_box_xywh"])], [None]
    for frame in frames[1:]:
        box, score = tracker.update(frame)
        boxes.append(box)
        scores.append(score)
    return boxes, scores


@pytest.fixture(scope="session")
def random_model():
    """The default HiFT network with seeded random weights (eval mode), for tests of plumbing."""
    import torch

    from hift.models.hift import build_model

    torch.manual_seed(0)
    return build_model().eval()


@pytest.fixture(scope="session")
def random_checkpoint(random_model, tmp_path_factory):
    """``random_model`` saved as a hift checkpoint."""
    from hift.io.checkpoint import save_checkpoint

    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt", random_model)
