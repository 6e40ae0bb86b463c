"""The tensorrt backend's CPU-side logic, without tensorrt or a GPU: the engine cache's keys and
its build-once reuse, the check of an engine's tensors against the exported graph's names, the
binding of one buffer per tensor by name and the backend contract over them, the exported
folder's manifest, and the one-line errors where tensorrt or CUDA is absent.

The stand-in engines below behave as TensorRT's do where our code meets them: an execution
context that reads its inputs from, and writes its outputs to, the addresses it was given (here
CPU memory of torch tensors), so a buffer bound to the wrong name gives the wrong numbers."""

import ctypes
import json
import sys
import types

import numpy as np
import pytest
import torch

from hift.deploy import tensorrt as trt_backend
from hift.deploy.onnx_export import FEATURE_NAMES, OUTPUT_NAMES, SEARCH_FEATURE_NAMES
from hift.errors import HiftError, InputError

INPUT, OUTPUT = "input-mode", "output-mode"
TEMPLATE_SHAPES = {"template_high": (1, 4, 6, 6), "template_middle": (1, 3, 6, 6), "template_low": (1, 2, 6, 6)}
SEARCH_LEVELS = {"search_high": (1, 4, 26, 26), "search_middle": (1, 3, 26, 26), "search_low": (1, 2, 26, 26)}
HEAD_SHAPES = {"cls1": (1, 2, 11, 11), "cls2": (1, 1, 11, 11), "loc": (1, 4, 11, 11)}


class StandInEngine:
    """An engine's I/O tensor API (the part :func:`io_tensors` reads) and what running it computes."""

    def __init__(self, inputs, outputs, compute):
        self.tensors = [(name, shape, INPUT) for name, shape in inputs.items()]
        self.tensors += [(name, shape, OUTPUT) for name, shape in outputs.items()]
        self.num_io_tensors, self.compute = len(self.tensors), compute

    def get_tensor_name(self, index):
        return self.tensors[index][0]

    def get_tensor_shape(self, name):
        return next(shape for tensor, shape, _ in self.tensors if tensor == name)

    def get_tensor_mode(self, name):
        return next(mode for tensor, _, mode in self.tensors if tensor == name)


class StandInContext:
    """An execution context: reads and writes float32 memory at the bound addresses."""

    def __init__(self, engine):
        self.engine, self.addresses, self.runs = engine, {}, 0

    def set_tensor_address(self, name, address):
        self.addresses[name] = address
        return True

    def _view(self, name):
        shape = self.engine.get_tensor_shape(name)
        pointer = ctypes.cast(self.addresses[name], ctypes.POINTER(ctypes.c_float))
        return np.ctypeslib.as_array(pointer, shape=shape)

    def execute_async_v3(self, stream):
        assert stream == 0  # CPU buffers: no CUDA stream
        self.runs += 1
        inputs = {name: self._view(name).copy() for name, _, mode in self.engine.tensors if mode == INPUT}
        outputs = {name for name, _, mode in self.engine.tensors if mode == OUTPUT}
        for name, value in self.engine.compute(inputs).items():
            if name in outputs:
                self._view(name)[...] = value
        return True


def template_engine():
    """template -> three levels, each filled with the mean of one colour plane (B, G, R)."""
    def compute(feeds):
        return {name: feeds["template"][0, channel].mean() for channel, name in enumerate(FEATURE_NAMES)}

    return StandInEngine({"template": (1, 3, 127, 127)}, TEMPLATE_SHAPES, compute)


def search_engine(outputs=None):
    """search + levels -> head outputs that each depend on one input, and the search levels."""
    def compute(feeds):
        search = feeds["search"]
        return {"cls1": search.mean() + 1000 * feeds["template_high"].mean(), "cls2": feeds["template_middle"].mean(),
                "loc": feeds["template_low"].mean(), "search_high": search[0, 0].mean(),
                "search_middle": search[0, 1].mean(), "search_low": search[0, 2].mean()}

    inputs = {"search": (1, 3, 287, 287), **TEMPLATE_SHAPES}
    return StandInEngine(inputs, outputs if outputs is not None else {**HEAD_SHAPES, **SEARCH_LEVELS}, compute)


def runner(engine):
    return trt_backend.EngineRunner(engine, StandInContext(engine), INPUT, "cpu", where=f"stand-in {id(engine)}")


def bgr_patch(side, blue, green, red):
    patch = np.empty((side, side, 3), np.uint8)
    patch[..., 0], patch[..., 1], patch[..., 2] = blue, green, red
    return patch


def test_the_cache_key_names_gpu_version_graph_and_precision():
    key = trt_backend.engine_cache_key("NVIDIA H100 80GB HBM3 sm90", "10.13.3.9", "0123abcd", "fp16")
    assert key == "NVIDIA_H100_80GB_HBM3_sm90__trt10.13.3.9__0123abcd__fp16"
    variants = {trt_backend.engine_cache_key(*parts) for parts in [
        ("NVIDIA H100 sm90", "10.13.3.9", "0123abcd", "fp16"), ("NVIDIA A100 sm80", "10.13.3.9", "0123abcd", "fp16"),
        ("NVIDIA H100 sm90", "10.12.0.36", "0123abcd", "fp16"), ("NVIDIA H100 sm90", "10.13.3.9", "89ef", "fp16"),
        ("NVIDIA H100 sm90", "10.13.3.9", "0123abcd", "fp32")]}
    assert len(variants) == 5
    assert "/" not in trt_backend.engine_cache_key("a/b: c", "10/x", "d", "fp16")


def test_the_cache_path_follows_the_graph_file_under_the_cache_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("HIFT_CACHE_DIR", str(tmp_path / "cache"))
    graph = tmp_path / "search.onnx"
    graph.write_bytes(b"graph one")
    first = trt_backend.engine_cache_path(graph, "GPU sm90", "10.13.3.9")
    assert first.parent == tmp_path / "cache" / "tensorrt" and first.suffix == ".engine"
    assert first.name.endswith("__fp16.engine") and trt_backend.graph_fingerprint(graph) in first.name
    assert trt_backend.engine_cache_path(graph, "GPU sm90", "10.13.3.9") == first
    graph.write_bytes(b"graph two")  # another model's weights: another engine
    assert trt_backend.engine_cache_path(graph, "GPU sm90", "10.13.3.9") != first


def test_an_engine_is_built_once_then_read_from_the_cache(tmp_path):
    built = []

    def build():
        built.append(1)
        return b"engine-bytes"

    def deserialize(data):
        return ("engine", data) if data == b"engine-bytes" else None

    path = tmp_path / "tensorrt" / "key.engine"
    assert trt_backend.load_or_build(path, build, deserialize) == (("engine", b"engine-bytes"), True)
    assert path.read_bytes() == b"engine-bytes"
    assert trt_backend.load_or_build(path, build, deserialize) == (("engine", b"engine-bytes"), False)
    assert len(built) == 1
    path.write_bytes(b"damaged")  # TensorRT returns None for a file it cannot read: built again
    assert trt_backend.load_or_build(path, build, deserialize)[1] and path.read_bytes() == b"engine-bytes"

    def refuses(data):
        if data != b"engine-bytes":
            raise RuntimeError("serialization assertion failed")
        return "engine"

    path.write_bytes(b"another version's engine")
    assert trt_backend.load_or_build(path, build, refuses) == ("engine", True) and len(built) == 3


def test_an_unwritable_cache_costs_only_the_build(tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache folder would be")
    path = blocker / "tensorrt" / "key.engine"
    assert trt_backend.load_or_build(path, lambda: b"e", lambda data: "engine") == ("engine", True)
    with pytest.raises(HiftError, match="cannot load the engine it has just built"):
        trt_backend.load_or_build(tmp_path / "x.engine", lambda: b"e", lambda data: None)


def test_the_engine_tensors_are_checked_against_the_graph_names():
    inputs, outputs = trt_backend.io_tensors(search_engine(), INPUT)
    assert list(inputs) == ["search", *FEATURE_NAMES] and inputs["search"] == (1, 3, 287, 287)
    assert list(outputs) == [*OUTPUT_NAMES, *SEARCH_FEATURE_NAMES] and outputs["loc"] == (1, 4, 11, 11)
    without_loc = search_engine({"cls1": HEAD_SHAPES["cls1"], "cls2": HEAD_SHAPES["cls2"]})
    with pytest.raises(HiftError, match="lacks loc"):
        trt_backend.TensorRTBackend(runner(template_engine()), runner(without_loc))
    renamed = StandInEngine({"input.1": (1, 3, 127, 127)}, TEMPLATE_SHAPES, lambda feeds: {})
    with pytest.raises(HiftError, match="lacks template; has unknown inputs input.1"):
        trt_backend.TensorRTBackend(runner(renamed), runner(search_engine()))


def test_every_tensor_gets_its_own_buffer_of_its_shape_by_name():
    engine = search_engine()
    bound = runner(engine)
    addresses = bound.context.addresses
    assert set(addresses) == {name for name, _, _ in engine.tensors} and len(set(addresses.values())) == len(addresses)
    for name, buffer in bound.buffers.items():
        assert addresses[name] == buffer.data_ptr() and tuple(buffer.shape) == engine.get_tensor_shape(name)
        assert buffer.dtype == torch.float32
    with pytest.raises(ValueError, match="template_high has shape"):
        bound.load("template_high", np.zeros((1, 4, 5, 5), np.float32))


def test_the_backend_keeps_the_contract_over_named_buffers():
    backend = trt_backend.TensorRTBackend(runner(template_engine()), runner(search_engine()), 7.0, 8)
    assert backend.name == "tensorrt" and backend.offers_search_features
    assert backend.feature_origin == 7.0 and backend.feature_stride == 8
    first = backend.template(bgr_patch(127, 10, 20, 30))
    assert [f.shape for f in first] == list(TEMPLATE_SHAPES.values()) and all(f.dtype == np.float32 for f in first)
    assert [float(f.mean()) for f in first] == [10.0, 20.0, 30.0]  # B, G, R planes in the graph's order
    later = backend.template(bgr_patch(127, 50, 60, 70))
    assert float(first[0].mean()) == 10.0  # a copy: the next template run leaves it alone
    with pytest.raises(RuntimeError, match="set_template"):
        backend.predict(bgr_patch(287, 1, 2, 3))
    backend.set_template([0.75 * a + 0.25 * b for a, b in zip(first, later)])  # the template policy's blend
    cls1, cls2, loc, features = backend.predict(bgr_patch(287, 1, 2, 3))
    assert features is None and (cls1.shape, cls2.shape, loc.shape) == ((2, 11, 11), (1, 11, 11), (4, 11, 11))
    assert np.allclose(cls1, 2.0 + 1000 * 20.0) and np.allclose(cls2, 30.0) and np.allclose(loc, 40.0)
    prediction = backend.predict(bgr_patch(287, 4, 5, 9), with_features=True)
    assert [float(level.mean()) for level in prediction.features] == [4.0, 5.0, 9.0]
    assert [level.shape for level in prediction.features] == list(SEARCH_LEVELS.values())
    assert np.allclose(cls1, 20002.0)  # the earlier prediction is not overwritten by the next run
    assert [float(level.mean()) for level in backend.features(bgr_patch(287, 6, 7, 8))] == [6.0, 7.0, 8.0]


def test_a_search_engine_without_the_levels_offers_no_features():
    backend = trt_backend.TensorRTBackend(runner(template_engine()), runner(search_engine(dict(HEAD_SHAPES))))
    assert not backend.offers_search_features
    backend.set_template(backend.template(bgr_patch(127, 1, 1, 1)))
    assert backend.predict(bgr_patch(287, 1, 1, 1), with_features=True).features is None


def test_the_exported_folder_gives_its_onnx_graphs_also_beside_ir(tmp_path):
    manifest = {"format": "hift-openvino-ir", "feature_stride": 8, "search_feature_origin": 31.5,
                "template": {"file": "template.onnx", "ir": {"xml": "template.xml", "bin": "template.bin"}},
                "search": {"file": "search.onnx", "ir": {"xml": "search.xml", "bin": "search.bin"}}}
    (tmp_path / "hift_onnx.json").write_text(json.dumps(manifest))
    (tmp_path / "template.onnx").write_bytes(b"t")
    with pytest.raises(InputError, match="search.onnx: not found in the exported folder"):
        trt_backend.exported_onnx_graphs(tmp_path)
    (tmp_path / "search.onnx").write_bytes(b"s")
    template, search, read = trt_backend.exported_onnx_graphs(tmp_path)
    assert (template.name, search.name, read["search_feature_origin"]) == ("template.onnx", "search.onnx", 31.5)
    (tmp_path / "hift_onnx.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="not an export manifest"):
        trt_backend.exported_onnx_graphs(tmp_path)


def test_only_tensorrt_10_builds_fp16_engines_here():
    trt_backend.check_tensorrt_version("10.13.3.9")
    for version in ("11.4.0.106", "8.6.1", "unknown"):
        with pytest.raises(InputError, match="TensorRT 10.x"):
            trt_backend.check_tensorrt_version(version)


def test_without_tensorrt_or_cuda_the_backend_fails_in_one_line(random_model, monkeypatch):
    from hift.deploy.registry import make_backend

    monkeypatch.setitem(sys.modules, "tensorrt", None)  # import tensorrt raises ImportError
    with pytest.raises(InputError, match=r"needs the 'tensorrt' extra"):
        make_backend("tensorrt", random_model, "cpu")
    monkeypatch.setitem(sys.modules, "tensorrt", types.ModuleType("tensorrt"))
    with pytest.raises(InputError, match="runs on a CUDA GPU only, not cpu"):
        make_backend("tensorrt", random_model, "cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(InputError, match="torch sees none"):
        trt_backend.make_tensorrt_backend(random_model, "cuda")


def test_hift_track_with_tensorrt_absent_is_one_line_exit_2(random_checkpoint, tmp_path, capsys, monkeypatch):
    import cv2

    from hift.cli.main import main

    monkeypatch.setitem(sys.modules, "tensorrt", None)
    frames = tmp_path / "frames"  # the boxes go beside the frame folder: nothing is written into an input
    frames.mkdir()
    cv2.imwrite(str(frames / "0000.png"), np.zeros((120, 160, 3), np.uint8))
    code = main(["track", str(frames), "--init", "50,40,30,20", "--weights", str(random_checkpoint),
                 "--backend", "tensorrt", "--boxes", str(tmp_path / "boxes.txt")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "tensorrt' extra" in err[0], err


def test_tensorrt_tracks_the_reference_sequence_near_eager_on_a_gpu(published_model, module_cache):
    # runs where a GPU and the tensorrt extra are present (scripts/gpu_speed.sh's machine); FP16
    # engines are not held to the float32 backends' 5e-4 px: half a pixel on a 41 x 28 px target
    pytest.importorskip("tensorrt", reason="the 'tensorrt' extra is not installed")
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA GPU")
    from conftest import shared_path, track_reference_sequence
    from hift.deploy.backends import EagerBackend
    from hift.tracking.tracker import HiFTTracker

    frames = np.load(shared_path("reference", "sequence.npz"))["frames"]
    outputs = json.loads(shared_path("reference", "tracker_outputs.json").read_text())
    engines = trt_backend.make_tensorrt_backend(published_model.to("cuda"), "cuda")
    got, _ = track_reference_sequence(HiFTTracker(backend=engines), frames, outputs)
    want, _ = track_reference_sequence(HiFTTracker(backend=EagerBackend(published_model.to("cpu"))), frames, outputs)
    distance = float(np.abs(np.array(got) - np.array(want)).max())
    print(f"tensorrt fp16: boxes within {distance:.2e} px of eager float32")
    assert distance <= 0.5
