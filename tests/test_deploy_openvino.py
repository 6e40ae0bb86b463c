"""The openvino backend: the exported ONNX graphs compiled by OpenVINO's CPU plugin track like the
published tracker (boxes within 5e-4 px, scores within 1e-4 on ../shared/reference's sequence),
blend templates as the other backends do, give the online filter its features, and run an
exported folder."""

import json

import numpy as np
import pytest

from conftest import shared_path, track_reference_sequence

pytest.importorskip("onnx", reason="the export needs the 'onnx' extra")
pytest.importorskip("openvino", reason="the 'openvino' extra is not installed")

from hift.deploy.backends import EagerBackend  # noqa: E402
from hift.deploy.registry import make_backend  # noqa: E402
from hift.deploy.onnx_export import export_onnx  # noqa: E402
from hift.deploy.openvino import OpenVinoBackend, compile_settings, load_exported_openvino  # noqa: E402
from hift.tracking.tracker import HiFTTracker  # noqa: E402


pytestmark = pytest.mark.usefixtures("module_cache")


@pytest.fixture(scope="module")
def model(published_model):
    return published_model


@pytest.fixture(scope="module")
def exported(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx")
    export_onnx(model, out)
    return out


@pytest.fixture(scope="module")
def reference_run():
    sequence = np.load(shared_path("reference", "sequence.npz"))
    return sequence["frames"], json.loads(shared_path("reference", "tracker_outputs.json").read_text())


def test_openvino_backend_tracks_like_the_reference(exported, reference_run):
    frames, outputs = reference_run
    backend, _ = load_exported_openvino(exported, threads=2)
    boxes, scores = track_reference_sequence(HiFTTracker(backend=backend), frames, outputs)
    distance = float(np.abs(np.array(boxes) - np.array(outputs["boxes_xywh"][:len(boxes)])).max())
    print(f"openvino: boxes within {distance:.2e} px of the reference")
    assert len(boxes) == len(outputs["boxes_xywh"]) and distance <= 5e-4
    assert max(abs(got - want) for got, want in zip(scores[1:], outputs["best_scores"][1:])) <= 1e-4


def test_openvino_blends_templates_and_gives_features_like_eager(model):
    rng = np.random.default_rng(3)
    first, later = (rng.integers(0, 256, (127, 127, 3), dtype=np.uint8) for _ in range(2))
    search = rng.integers(0, 256, (287, 287, 3), dtype=np.uint8)
    eager, runtime = EagerBackend(model), make_backend("openvino", model, "cpu")
    assert isinstance(runtime, OpenVinoBackend) and runtime.offers_search_features
    assert runtime.feature_origin == model.search_feature_origin and runtime.feature_stride == model.feature_stride
    for backend in (eager, runtime):  # the template policy's blend, (1 - w) x first + w x later
        blended = [0.7 * a + 0.3 * b for a, b in zip(backend.template(first), backend.template(later))]
        backend.set_template(blended)
    *want, want_features = eager.predict(search, with_features=True)
    *got, got_features = runtime.predict(search, with_features=True)
    for a, b in zip(got, want):
        assert a.dtype == np.float32 and a.shape == b.shape
        assert np.all(np.abs(a - b) <= 1e-4 * (1 + np.abs(b))), np.abs(a - b).max()
    for a, b in zip(got_features, want_features):
        assert a.shape == b.shape and np.abs(a - b).max() <= 1e-4 * (1 + np.abs(b).max())
    # the outputs are copies: the next inference does not change what the tracker holds
    kept = got[0].copy()
    runtime.predict(rng.integers(0, 256, (287, 287, 3), dtype=np.uint8))
    assert np.array_equal(kept, got[0])


_SIGNAL_AFTER_BACKENDS = r"""
import gc, signal, sys
from pathlib import Path
from hift.deploy.openvino import OpenVinoBackend
folder = Path(sys.argv[1])
handled = []
signal.signal(signal.SIGUSR1, lambda *_: handled.append(True))
first, second = (OpenVinoBackend(folder / "template.onnx", folder / "search.onnx", threads=1, cache=False)
                 for _ in range(2))
del first, second  # four compiled models, destroyed in no stack order
gc.collect()
signal.raise_signal(signal.SIGUSR1)  # a Python handler runs on the thread's alternate signal stack
print("handled" if handled else "not handled")
"""


def test_a_signal_with_a_python_handler_still_arrives_after_openvino_backends_are_destroyed(exported):
    import subprocess
    import sys

    # the child has faulthandler's alternate stack, as pytest and PYTHONFAULTHANDLER=1 give a process
    done = subprocess.run([sys.executable, "-X", "faulthandler", "-c", _SIGNAL_AFTER_BACKENDS, str(exported)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "handled", (done.returncode, done.stderr[-2000:])


def test_openvino_leaves_the_thread_its_own_alternate_signal_stack(exported):
    import ctypes
    import gc

    from hift.deploy import signal_stack

    before = signal_stack.current_signal_stack()
    if before is None:
        pytest.skip("sigaltstack is read on Linux only")
    backend = OpenVinoBackend(exported / "template.onnx", exported / "search.onnx", threads=1, cache=False)
    during = signal_stack.current_signal_stack()
    owned = {ctypes.addressof(stack) for stack in signal_stack._owned.values()}
    assert during.ss_sp == before.ss_sp or during.ss_sp in owned  # not the plugin's stack
    assert during.ss_size >= before.ss_size
    del backend
    gc.collect()
    after = signal_stack.current_signal_stack()
    assert (after.ss_sp, after.ss_size, after.ss_flags) == (during.ss_sp, during.ss_size, during.ss_flags)


def test_compile_settings_follow_the_threads():
    settings = compile_settings(3)
    assert settings["INFERENCE_NUM_THREADS"] == 3 and settings["PERFORMANCE_HINT"] == "LATENCY"
    assert settings["INFERENCE_PRECISION_HINT"] == "f32"


def test_track_runs_an_exported_folder_with_openvino(exported, tmp_path):
    import cv2

    from hift.cli.main import main

    frames = np.load(shared_path("reference", "sequence.npz"))["frames"][:4]
    folder = tmp_path / "frames"  # the boxes go beside the frame folder: nothing is written into an input
    folder.mkdir()
    for index, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"{index:04d}.png"), frame)
    out = tmp_path / "boxes.txt"
    assert main(["track", str(folder), "--init", "100,80,40,30", "--weights", str(exported), "--device", "cpu",
                 "--backend", "openvino", "--boxes", str(out)]) == 0
    assert len(out.read_text().splitlines()) == 4


def test_bench_times_any_list_of_backends_interleaved_in_one_run():
    from itertools import groupby

    from hift.deploy.bench import run_bench
    from hift.factory import build_tracker

    calls = []

    def recording(model, backend, **kwargs):  # each search step says which backend ran it
        tracker = build_tracker(model, backend=backend, **kwargs)
        predict = tracker.backend.predict
        tracker.backend.predict = lambda *a, **k: calls.append(backend) or predict(*a, **k)
        return tracker

    result = run_bench(recording, backend="fused", compare=["onnxruntime", "openvino"], frames=2, repeats=2,
                       threads=1, progress=False)
    assert result["backend"] == "fused" and [c["backend"] for c in result["compared"]] == ["onnxruntime", "openvino"]
    for other in result["compared"]:
        assert len(other["fps_runs"]) == 2 and other["ratio"] == pytest.approx(result["fps"] / other["fps"]["median"])
    # the warm-up pass, then each repeat runs every backend in turn
    assert [name for name, _ in groupby(calls)] == ["fused", "onnxruntime", "openvino"] * 3
