"""Shared test fixtures. Data in ../shared is optional on a workstation (tests that need it skip
with a reason) and required in CI (``CI=true``), where a missing path fails the test naming it."""

import os
import sys
import time
from pathlib import Path

import pytest

from hift.cli.main import share_cpu_fairly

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
# Idle OpenMP threads sleep instead of spinning, as in every hift command, before torch is
# imported: two test workers share the cores, and a spinning pool of one test takes the time the
# other worker's test needs. A policy set by the caller is kept.
share_cpu_fairly()

for _name, _folder in SHARED_ENVIRONMENT.items():
    if _folder.is_dir():
        os.environ.setdefault(_name, str(_folder))


def in_ci() -> bool:
    """Whether the tests run in CI (``CI=true``, as CI services set it), where ../shared is always present."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def shared_path(*parts: str) -> Path:
    """Path under ../shared; when it is absent the test skips with a clear reason, or, in CI, fails
    naming the path (there a skip would silently drop every test against the published vectors)."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        reason = f"needs {path} (the shared reference/data folder beside the checkout); not present"
        if in_ci():
            pytest.fail(f"CI=true: {reason}", pytrace=False)
        pytest.skip(reason)
    return path


# A child ``hift`` that stops at a chosen point and waits there: the test signals it at a known
# moment instead of racing it. The hold point is the COUNT-th atomic rename onto a file named
# TARGET (a result, a checkpoint) or the COUNT-th time the run asks whether a stop was requested
# (``StopRequest.requested``, between training steps). The child writes the barrier file when it
# arrives and waits for the go file (or a signal); it never waits longer than HOLD_LIMIT_S.
HOLD_LIMIT_S = 600
_HELD_CHILD = r"""
import os, sys, time
from pathlib import Path
kind, target, count, barrier, go = sys.argv[1], sys.argv[2], int(sys.argv[3]), Path(sys.argv[4]), Path(sys.argv[5])
seen = [0]
def hold():
    seen[0] += 1
    if seen[0] == count:
        barrier.touch()
        deadline = time.monotonic() + LIMIT
        while not go.exists() and time.monotonic() < deadline:
            time.sleep(0.005)
if kind == "replace":
    _replace = os.replace
    def replace(src, dst, *args, **kwargs):
        _replace(src, dst, *args, **kwargs)
        if os.path.basename(os.fspath(dst)) == target:
            hold()
    os.replace = replace
else:
    from hift.io.signals import StopRequest
    _requested = StopRequest.requested.fget
    def requested(self):
        hold()
        return _requested(self)
    StopRequest.requested = property(requested)
sys.argv = ["hift", *sys.argv[6:]]
from hift.cli.main import main
sys.exit(main())
"""


class HeldRun:
    """A ``hift`` child process held at a barrier (see :data:`_HELD_CHILD`); ``wait_held()`` blocks
    until it arrives, ``release()`` lets it go on."""

    def __init__(self, folder: Path, hift_args, *, after_replace=None, stop_check=None, count=1, **popen):
        import subprocess

        folder.mkdir(parents=True, exist_ok=True)
        self.barrier, self.go = folder / "held.barrier", folder / "held.go"
        kind, target = ("replace", after_replace) if after_replace else ("stop_check", "-")
        assert after_replace or stop_check, "name a hold point"
        count = count if after_replace else stop_check
        code = _HELD_CHILD.replace("LIMIT", str(HOLD_LIMIT_S))
        self.process = subprocess.Popen([sys.executable, "-c", code, kind, target, str(count), str(self.barrier),
                                         str(self.go), *map(str, hift_args)], **popen)
        self.pid = self.process.pid

    def wait_held(self, timeout: float = 300) -> None:
        """Block until the child reached its hold point; fails if it ended or never arrived."""
        deadline = time.monotonic() + timeout
        while not self.barrier.exists():
            if self.process.poll() is not None:
                pytest.fail(f"the child ended (exit {self.process.returncode}) before its hold point: "
                            f"{self.process.communicate()}", pytrace=False)
            assert time.monotonic() < deadline, f"the child did not reach its hold point in {timeout} s"
            time.sleep(0.01)

    def release(self) -> None:
        self.go.touch()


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
    from hift.deploy.backends import make_onnx_backend
    from hift.deploy.registry import make_backend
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


@pytest.fixture(scope="module")
def module_cache(tmp_path_factory):
    """``HIFT_CACHE_DIR`` of the test module's own for its duration (not the user's cache): what
    the backends measure, trace or export is done once per module."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HIFT_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        yield


@pytest.fixture(scope="module")
def published_model():
    """The network with the released weights of the reference vectors (eval mode)."""
    from hift.io.checkpoint import load_model

    return load_model(shared_path("reference", "official_layout_weights.pth"))
