"""``--backend auto``: the fastest candidate measured on this machine for this model, measured once
and cached (fake timers here); an explicit backend never measures; and start-up stays out of the
per-frame times (``hift test``'s time files, ``hift track``'s FPS)."""

import os

import numpy as np
import pytest

from hift.deploy import auto
from hift.deploy.backends import FusedBackend
from hift.deploy.registry import make_backend
from hift.models.hift import build_model


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HIFT_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def model():
    import torch

    torch.manual_seed(0)
    return build_model().eval()


class FakeBackend:
    def __init__(self, name):
        self.name = name


def _fake_timer(seconds):
    calls = []

    def measure(backends):
        calls.append(sorted(backends))
        return {name: seconds[name] for name in backends}

    return measure, calls


def test_the_fastest_measured_backend_is_chosen_once_and_cached(model, capsys):
    candidates = ["fused", "onnxruntime", "openvino"]
    measure, calls = _fake_timer({"fused": 0.030, "onnxruntime": 0.020, "openvino": 0.012})
    name, built = auto.choose_backend(model, "cpu", FakeBackend, measure=measure, candidates=candidates)
    assert name == "openvino" and isinstance(built, FakeBackend) and built.name == "openvino"
    assert calls == [sorted(candidates)]
    lines = [line for line in capsys.readouterr().err.splitlines() if "backend auto" in line]
    assert len(lines) == 1 and "openvino" in lines[0] and "12.0 ms" in lines[0]
    # a second run reads the choice: nothing is built or measured
    built_now = []
    name, built = auto.choose_backend(model, "cpu", lambda n: built_now.append(n), measure=measure,
                                      candidates=candidates)
    assert (name, built, built_now, len(calls)) == ("openvino", None, [], 1)
    assert "backend auto: openvino" in capsys.readouterr().err
    # another candidate set is another measurement
    name, _ = auto.choose_backend(model, "cpu", FakeBackend, measure=measure, candidates=["fused", "onnxruntime"])
    assert name == "onnxruntime" and len(calls) == 2


def test_the_choice_is_keyed_by_threads_waiting_and_architecture(model, monkeypatch):
    import torch

    threads = torch.get_num_threads()
    key = auto.choice_key(model, torch.device("cpu"), ["fused"])
    try:
        torch.set_num_threads(threads + 1)
        assert auto.choice_key(model, torch.device("cpu"), ["fused"]) != key
    finally:
        torch.set_num_threads(threads)
    original = os.environ.get("OMP_WAIT_POLICY")
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE" if original != "ACTIVE" else "PASSIVE")
    assert auto.choice_key(model, torch.device("cpu"), ["fused"]) != key
    if original is None:
        monkeypatch.delenv("OMP_WAIT_POLICY")
    else:
        monkeypatch.setenv("OMP_WAIT_POLICY", original)
    assert auto.choice_key(model, torch.device("cpu"), ["fused"]) == key
    torch.manual_seed(1)
    other_weights = build_model().eval()  # the weights do not change the speed: one measurement
    assert auto.choice_key(other_weights, torch.device("cpu"), ["fused"]) == key
    from hift.models.config import ModelConfig

    narrower = build_model(ModelConfig(d_model=96)).eval()
    assert auto.choice_key(narrower, torch.device("cpu"), ["fused"]) != key


def test_a_gpu_or_a_single_candidate_measures_nothing(model):
    measure, calls = _fake_timer({})
    assert auto.choose_backend(model, "cuda", FakeBackend, measure=measure) == ("fused", None)
    assert auto.choose_backend(model, "cpu", FakeBackend, measure=measure, candidates=["fused"]) == ("fused", None)
    assert calls == []


def test_make_backend_auto_builds_the_choice_and_an_explicit_backend_never_measures(model, monkeypatch):
    monkeypatch.setattr(auto, "installed_candidates", lambda: ["fused"])
    assert isinstance(make_backend("auto", model, "cpu"), FusedBackend)

    def refuse(*args, **kwargs):
        raise AssertionError("an explicit backend must not measure")

    monkeypatch.setattr(auto, "choose_backend", refuse)
    assert isinstance(make_backend("fused", model, "cpu"), FusedBackend)


def test_the_commands_default_to_auto():
    import argparse

    from hift.cli.main import build_parser

    parser = build_parser()
    commands = next(action for action in parser._actions if isinstance(action, argparse._SubParsersAction)).choices
    for name in ("track", "test", "bench", "demo"):
        assert commands[name].get_default("backend") == "auto", name
    assert parser.parse_args(["bench", "--backend", "fused"]).backend == "fused"
    assert parser.parse_args(["bench", "--compare", "fused,onnxruntime,openvino"]).compare == [
        "fused", "onnxruntime", "openvino"]


class _Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


class _TuningBackend:
    """A backend whose first search crop costs 10 s of start-up (as the fused backend's tuning)."""

    def __init__(self, clock):
        self.clock, self.startup_seconds, self.tuned = clock, 0.0, False


class _FakeTracker:
    def __init__(self, clock):
        self.clock, self.backend = clock, _TuningBackend(clock)

    def init(self, frame, box):
        self.box = box
        self.clock.now += 0.01

    def update(self, frame):
        if not self.backend.tuned:
            self.backend.tuned = True
            self.clock.now += 10.0
            self.backend.startup_seconds += 10.0
        self.clock.now += 0.02
        return self.box, 1.0


def test_time_files_hold_per_frame_times_and_the_start_up_is_apart(tmp_path, monkeypatch):
    import cv2

    from hift.evaluation import experiment
    from hift.evaluation.benchmarks import Benchmark, Sequence
    from hift.evaluation.results import read_times, result_path, time_path
    from hift.tracking import run as run_module

    clock = _Clock()
    monkeypatch.setattr(run_module.time, "perf_counter", clock)  # hift test's frames go through run_tracker
    paths = []
    for index in range(4):
        path = tmp_path / f"{index:04d}.png"
        cv2.imwrite(str(path), np.zeros((40, 50, 3), np.uint8))
        paths.append(path)
    sequence = Sequence("seq", paths, np.array([[5.0, 5.0, 10.0, 10.0]] * 4))
    tracker = _FakeTracker(clock)
    summary = experiment.run_benchmark(lambda: tracker, Benchmark("bench", tmp_path, [sequence]), tmp_path / "res",
                                       "fake", progress=False)
    times = read_times(time_path(result_path(tmp_path / "res", "bench", "fake", "seq")))
    np.testing.assert_allclose(times, [0.01, 0.02, 0.02, 0.02], atol=1e-9)
    assert summary.startup_seconds == pytest.approx(10.0) and "start-up 10.0 s apart" in summary.line()
    # hift track's loop: the same split
    clock.now, tracker = 0.0, _FakeTracker(clock)
    monkeypatch.setattr(run_module.time, "perf_counter", clock)
    frames = [(index, np.zeros((40, 50, 3), np.uint8)) for index in range(4)]
    result = run_module.run_tracker(tracker, frames, (5.0, 5.0, 10.0, 10.0))
    assert result.tracker_seconds == pytest.approx(0.07) and result.startup_seconds == pytest.approx(10.0)
