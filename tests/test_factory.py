"""hift.build_tracker: one way to build a tracker, the same from Python and from the CLI."""

import pickle

import pytest
import torch

import hift
from hift.errors import InputError
from hift.factory import TrackerMaker, build_tracker, parse_params
from hift.io.checkpoint import save_checkpoint
from hift.models.hift import build_model
from hift.tracking.params import TrackerParams
from hift.tracking.tracker import HiFTTracker


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt", build_model().eval(),
                           tracker_params={"lr": 0.25})


def test_python_and_cli_defaults_agree(checkpoint):
    from_python = HiFTTracker.from_checkpoint(checkpoint, device="cpu")
    from_factory = hift.build_tracker(checkpoint, device="cpu")
    # both take the factory's default, auto: the same backend measured fastest here (cached)
    assert from_python.backend.name == from_factory.backend.name in ("fused", "onnxruntime", "openvino")
    assert from_python.params == from_factory.params and from_python.params.lr == 0.25  # the checkpoint's own


def test_every_command_defaults_to_the_factorys_backend():
    import argparse

    from hift.cli import bench_cmd, demo_cmd, test_cmd, track_cmd
    from hift.factory import DEFAULT_BACKEND

    for command in (track_cmd, test_cmd, bench_cmd, demo_cmd):
        parser = command.add_parser(argparse.ArgumentParser().add_subparsers())
        assert parser.get_default("backend") == DEFAULT_BACKEND == "auto", command.__name__


def test_params_go_over_the_checkpoint_and_name_where_they_came_from(checkpoint):
    tracker = build_tracker(checkpoint, backend="eager", device="cpu", params=["window_influence=0.5"])
    assert (tracker.backend.name, tracker.params.lr, tracker.params.window_influence) == ("eager", 0.25, 0.5)
    with pytest.raises(InputError, match=r"^--param: unknown tracker parameter 'nope'"):
        build_tracker(checkpoint, backend="eager", device="cpu", params=["nope=1"])
    with pytest.raises(InputError, match=r"^tracker parameters: unknown tracker parameter 'nope'"):
        HiFTTracker.from_checkpoint(checkpoint, device="cpu", nope=1)
    with pytest.raises(InputError, match="unknown backend 'tvm'"):
        build_tracker(checkpoint, backend="tvm", device="cpu")


def test_a_model_in_memory_runs_with_the_published_parameters_unless_told():
    model = build_model().eval()
    tracker = build_tracker(model, backend="eager", device="cpu")
    assert tracker.params == TrackerParams() and tracker.backend.model is model
    tuned = build_tracker(model, backend="eager", device="cpu", params=TrackerParams(lr=0.1))
    assert tuned.params == TrackerParams(lr=0.1)


def test_tracker_maker_builds_hift_once_and_pickles_without_it(checkpoint):
    maker = TrackerMaker("hift", str(checkpoint), backend="eager", device="cpu", params=["lr=0.2"])
    tracker = maker()
    assert maker() is tracker and tracker.params.lr == 0.2
    assert pickle.loads(pickle.dumps(maker))._tracker is None
    with pytest.raises(InputError, match="--param is for --tracker hift, not csrt"):
        TrackerMaker("csrt", params=["lr=0.2"])


def test_parse_params_refuses_what_is_not_name_value():
    assert parse_params(["a=1", " b = 2 "]) == {"a": "1", "b": "2"}
    with pytest.raises(InputError, match="expected NAME=VALUE"):
        parse_params(["a"])
