"""Tracker parameters: strict overrides (``--param``, ``HiFTTracker.from_checkpoint``), parameters
stored in a checkpoint (``hift export --format checkpoint``) and used by ``hift track``."""

import cv2
import numpy as np
import pytest
import torch

from conftest import backends_of
from hift.cli.main import main
from hift.errors import InputError
from hift.io.checkpoint import read_checkpoint, save_checkpoint
from hift.models.hift import build_model
from hift.tracking.tracker import HiFTTracker, TrackerParams, tracker_params_from_checkpoint
from hift.tracking.backend import TrackerBackend
from hift.tracking.template import blend_features


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt", build_model().eval())


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    from hift.data.synthetic import make_sequence

    folder = tmp_path_factory.mktemp("clip")
    images, boxes = make_sequence(seed=3, num_frames=6)
    for index, frame in enumerate(images):
        cv2.imwrite(str(folder / f"{index:04d}.png"), frame)
    return folder, boxes[0]


@pytest.mark.parametrize("overrides, needle", [
    ({"windows_influence": 0.5}, "unknown tracker parameter 'windows_influence'"),
    ({"lr": 1.5}, "lr must lie in [0, 1]"),
    ({"window_influence": -0.1}, "window_influence must lie in [0, 1]"),
    ({"penalty_k": "abc"}, "penalty_k must be a number"),
    ({"instance_size": 287.5}, "instance_size must be an integer"),
    ({"min_size": 0}, "min_size must be positive"),
    ({"cls1_weight": 0, "cls2_weight": 0}, "cannot both be 0"),
    ({"template_update": 1.2}, "template_update must lie in [0, 1]"),
    ({"template_update_every": 0}, "template_update_every must be positive"),
    ({"template_update_every": 2.5}, "template_update_every must be an integer"),
    ({"online_filter": 2}, "online_filter must be 0 (off) or 1 (on)"),
    ({"online_lr": 1.5}, "online_lr must lie in [0, 1]"),
    ({"online_mask": 0}, "online_mask must be positive"),
    ({"online_sigma": -1}, "online_sigma must be positive"),
    ({"instance_size": 255}, "instance_size is fixed at 287"),
    ({"exemplar_size": 128}, "exemplar_size is fixed at 127"),
])
def test_bad_overrides_are_one_line_input_errors(overrides, needle):
    with pytest.raises(InputError) as error:
        TrackerParams().with_overrides(overrides, "--param")
    assert needle in str(error.value) and str(error.value).startswith("--param")


def test_overrides_keep_the_other_values_and_types():
    params = TrackerParams().with_overrides({"window_influence": "0.55", "template_update_every": "3",
                                             "instance_size": "287"})
    assert params.window_influence == 0.55 and params.template_update_every == 3
    assert isinstance(params.template_update_every, int) and params.instance_size == 287
    assert params.penalty_k == TrackerParams().penalty_k and params.lr == TrackerParams().lr


def test_checkpoint_without_parameters_gives_the_published_ones(checkpoint):
    assert tracker_params_from_checkpoint(read_checkpoint(checkpoint)) == TrackerParams()


def test_exported_checkpoint_carries_parameters_to_the_tracker(checkpoint, tmp_path, capsys):
    out = tmp_path / "tuned.pt"
    assert main(["export", "--format", "checkpoint", str(out), "--weights", str(checkpoint),
                 "--param", "window_influence=0.6", "--param", "lr=0.4"]) == 0
    data = read_checkpoint(out)
    assert "optimizer" not in data and data["tracker_params"]["window_influence"] == 0.6
    tracker = HiFTTracker.from_checkpoint(out, device="cpu")
    assert (tracker.params.window_influence, tracker.params.lr) == (0.6, 0.4)
    assert HiFTTracker.from_checkpoint(out, device="cpu", lr=0.2).params.lr == 0.2
    # a later export keeps the stored parameters unless overridden again
    again = tmp_path / "again.pt"
    assert main(["export", "--format", "checkpoint", str(again), "--weights", str(out), "--param", "lr=0.1"]) == 0
    stored = read_checkpoint(again)["tracker_params"]
    assert (stored["window_influence"], stored["lr"]) == (0.6, 0.1)


def test_track_uses_the_parameters(checkpoint, frames, tmp_path, capsys):
    folder, box = frames
    init = ",".join(f"{v:.1f}" for v in box)
    results = {}
    for influence in ("0", "1"):
        out = tmp_path / f"wi{influence}.txt"
        assert main(["track", str(folder), "--init", init, "--weights", str(checkpoint), "--device", "cpu",
                     "--param", f"window_influence={influence}", "--boxes", str(out)]) == 0
        results[influence] = np.loadtxt(out, delimiter=",")
    assert results["0"].shape == results["1"].shape == (6, 4)
    # window influence 1 ranks the cells by the cosine window alone, 0 by the network alone
    assert not np.allclose(results["0"][1:], results["1"][1:])


@pytest.mark.parametrize("args, needle", [
    (["--param", "window_influence"], "expected NAME=VALUE"),
    (["--param", "bogus=1"], "unknown tracker parameter 'bogus'"),
    (["--param", "instance_size=255"], "instance_size is fixed at 287"),
    (["--param", "exemplar_size=111"], "exemplar_size is fixed at 127"),
])
def test_track_bad_param_exits_2(args, needle, checkpoint, frames, capsys):
    folder, box = frames
    code = main(["track", str(folder), "--init", "10,10,20,20", "--weights", str(checkpoint), "--device", "cpu", *args])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and needle in lines[0] and lines[0].startswith("hift: error:")


def test_param_is_refused_for_peer_trackers(tmp_path, capsys):
    from hift.data.synthetic import make_sequence, write_sequence

    write_sequence(tmp_path / "bench" / "clip", *make_sequence(seed=1, num_frames=3))
    code = main(["test", "--dataset", "folder", "--root", str(tmp_path / "bench"), "--tracker", "csrt",
                 "--results", str(tmp_path / "r"), "--param", "lr=0.1"])
    assert code == 2 and "--param is for --tracker hift" in capsys.readouterr().err


class _Spy(TrackerBackend):
    """A backend wrapper that records the template crops it runs and the templates it is given."""

    name = "spy"

    def __init__(self, inner):
        self.inner, self.crops, self.templates = inner, [], []

    def template(self, patch):
        self.crops.append(patch.copy())
        return self.inner.template(patch)

    def set_template(self, features):
        self.templates.append([np.array(level) for level in features])
        self.inner.set_template(features)

    def predict(self, patch, with_features=False):
        return self.inner.predict(patch, with_features)


def _track(tracker, frames):
    folder, box = frames
    images = [cv2.imread(str(path)) for path in sorted(folder.glob("*.png"))]
    tracker.init(images[0], box)
    return [tracker.update(image)[0] for image in images[1:]]


def test_template_update_blends_the_first_template_with_the_latest(checkpoint, frames):
    tracker = HiFTTracker.from_checkpoint(checkpoint, device="cpu", backend="eager", template_update=0.25,
                                          template_update_every=2)
    torch_backend = tracker.backend
    tracker.backend = spy = _Spy(torch_backend)
    _track(tracker, frames)
    assert len(spy.crops) == len(spy.templates) == 3  # the first template, then blends after updates 2 and 4 of 5
    assert spy.crops[-1].shape == (127, 127, 3)
    first = spy.templates[0]
    latest = torch_backend.template(spy.crops[-1])
    for blended, a, b, used in zip(spy.templates[-1], first, latest, torch_backend.template_features):
        assert np.allclose(blended, 0.75 * a + 0.25 * b, atol=1e-6)
        assert not np.allclose(blended, a, atol=1e-4)  # the update changed the template
        assert torch.equal(used, torch.from_numpy(blended))  # and the backend runs with it

    fixed = HiFTTracker.from_checkpoint(checkpoint, device="cpu", backend="eager")  # published: the template never changes
    fixed.backend = spy = _Spy(fixed.backend)
    _track(fixed, frames)
    assert len(spy.crops) == len(spy.templates) == 1


def test_backends_blend_templates_alike(checkpoint, tmp_path):
    from hift.io.checkpoint import load_model

    model = load_model(checkpoint, device="cpu")
    rng = np.random.default_rng(0)
    first, latest = (rng.integers(0, 256, (127, 127, 3), dtype=np.uint8) for _ in range(2))
    search = rng.integers(0, 256, (287, 287, 3), dtype=np.uint8)
    outputs = {}
    for name, backend in backends_of(model, tmp_path):
        first_features = backend.template(first)
        backend.set_template(first_features)
        before = backend.predict(search)[:3]
        backend.set_template(blend_features(first_features, backend.template(latest), 0.4))
        outputs[name] = backend.predict(search)[:3]
        assert not np.allclose(outputs[name][0], before[0], atol=1e-4)
    for name in ("fused", "onnxruntime"):
        for got, want in zip(outputs[name], outputs["eager"]):
            np.testing.assert_allclose(got, want, atol=2e-3)


@pytest.mark.parametrize("parameter, needle", [
    ("template_update=0.3", "template_update needs a backend that can blend templates; the plain backend cannot"),
    ("online_filter=1", "online_filter needs a backend that gives its backbone features; the plain backend cannot"),
])
def test_tracker_extensions_need_a_backend_that_can_do_them(parameter, needle, frames):
    class PlainBackend(TrackerBackend):
        name = "plain"

        offers_template_update = False

        def template(self, patch):
            raise AssertionError("not reached")

        def set_template(self, features):
            pass

        def predict(self, patch, with_features=False):
            raise AssertionError("not reached")

    name, value = parameter.split("=")
    tracker = HiFTTracker(params=TrackerParams().with_overrides({name: value}), backend=PlainBackend())
    with pytest.raises(InputError) as error:
        _track(tracker, frames)
    assert str(error.value) == needle
