"""The ``tensorrt`` backend: the two graphs of ``hift export --format onnx`` built into TensorRT
engines in FP16 and run on a CUDA GPU (needs the ``tensorrt`` extra and a GPU).

Each graph (template branch; search branch + head, which also returns the search crop's backbone
levels for the online filter) becomes one engine with its inputs and outputs bound by name: the
engine's input/output tensors must be exactly the graph's names, checked at construction. The
engines compute in FP16 where TensorRT finds it faster (the builder's FP16 flag; inputs and
outputs stay float32), so boxes move by more than the float32 backends' 5e-4 px.

Built engines are cached under ``$HIFT_CACHE_DIR/tensorrt/`` in files named by
:func:`engine_cache_key`: the GPU, the TensorRT version, the graph's fingerprint (a digest of the
ONNX file) and the precision, so that another GPU, TensorRT release, model or precision builds
anew; an engine file TensorRT cannot read is built again. Device buffers are torch CUDA tensors,
one per input/output tensor, made once and bound to the execution context by name; the template
features stay on the GPU between frames. Patches are uint8 (H, W, 3) BGR; outputs float32 numpy
arrays (2, h, w), (1, h, w), (4, h, w).

Nothing here imports ``tensorrt`` at module level: the registry lists the backend everywhere and
the first use says in one line what is missing.
"""

from __future__ import annotations

import hashlib
import re
from functools import lru_cache
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from hift.deploy.onnx_export import FEATURE_NAMES, MANIFEST, OUTPUT_NAMES, SEARCH_FEATURE_NAMES, read_manifest
from hift.errors import HiftError, InputError
from hift.tracking.backend import Prediction, TrackerBackend

PRECISION = "fp16"
#: the TensorRT releases whose builder has the FP16 flag this backend builds with (11 removed it)
SUPPORTED_MAJOR = 10
WORKSPACE_BYTES = 1 << 30


def require_tensorrt():
    """The ``tensorrt`` module, or an InputError saying which extra installs it."""
    try:
        import tensorrt
    except ImportError:
        raise InputError("the tensorrt backend needs the 'tensorrt' extra and a CUDA GPU: "
                         "pip install 'hift-tracker[tensorrt]'") from None
    return tensorrt


def require_cuda(device: Union[str, torch.device]) -> torch.device:
    """``device`` as a CUDA torch device, or an InputError saying why TensorRT cannot run there."""
    device = torch.device(device)
    if device.type != "cuda":
        raise InputError(f"the tensorrt backend runs on a CUDA GPU only, not {device.type} (use --device cuda)")
    if not torch.cuda.is_available():
        raise InputError("the tensorrt backend needs a CUDA GPU, and torch sees none here (use another --backend)")
    return device


def graph_fingerprint(path: Union[str, Path]) -> str:
    """Hex digest (16 characters) of an ONNX file's bytes: the graph and its weights."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def _safe(text: str) -> str:
    """``text`` with every run of characters other than letters, digits, ``.`` and ``-`` as one ``_``."""
    return re.sub(r"[^A-Za-z0-9.-]+", "_", text).strip("_") or "unknown"


def engine_cache_key(gpu_name: str, tensorrt_version: str, graph_digest: str, precision: str = PRECISION) -> str:
    """The engine cache's file stem: ``<GPU>__trt<version>__<graph digest>__<precision>``, each part
    made file-name safe (an engine runs only on the GPU model and TensorRT release that built it)."""
    return "__".join((_safe(gpu_name), "trt" + _safe(tensorrt_version), _safe(graph_digest), _safe(precision)))


def engine_cache_path(graph_path: Union[str, Path], gpu_name: str, tensorrt_version: str,
                      precision: str = PRECISION) -> Path:
    """Where the engine of the ONNX graph ``graph_path`` is cached: ``$HIFT_CACHE_DIR/tensorrt/<key>.engine``."""
    from hift.deploy.tuning_cache import cache_dir

    key = engine_cache_key(gpu_name, tensorrt_version, graph_fingerprint(graph_path), precision)
    return cache_dir() / "tensorrt" / f"{key}.engine"


def load_or_build(path: Path, build: Callable[[], bytes], deserialize: Callable[[bytes], object]):
    """The engine deserialized from the cached file ``path``, else (absent, or a file ``deserialize``
    refuses by returning None or raising) from ``build()``, whose bytes are then cached atomically;
    an unwritable cache only costs the build next time. Returns (engine, whether it was built)."""
    from hift.io.atomic import write_bytes_atomic

    if path.is_file():
        try:
            engine = deserialize(path.read_bytes())
        except Exception:  # a damaged or foreign file: TensorRT raises its own types
            engine = None
        if engine is not None:
            return engine, False
    data = build()
    engine = deserialize(data)
    if engine is None:
        raise HiftError(f"{path.name}: TensorRT cannot load the engine it has just built")
    try:
        write_bytes_atomic(path, data)
    except (OSError, InputError):
        pass
    return engine, True


def io_tensors(engine, input_mode) -> Tuple[Dict[str, Tuple[int, ...]], Dict[str, Tuple[int, ...]]]:
    """({input name: shape}, {output name: shape}) of a TensorRT engine, by its I/O tensor API;
    ``input_mode``: the value ``engine.get_tensor_mode`` gives an input (``TensorIOMode.INPUT``)."""
    inputs, outputs = {}, {}
    for index in range(engine.num_io_tensors):
        name = engine.get_tensor_name(index)
        shape = tuple(int(size) for size in engine.get_tensor_shape(name))
        (inputs if engine.get_tensor_mode(name) == input_mode else outputs)[name] = shape
    return inputs, outputs


def check_bindings(inputs: Sequence[str], outputs: Sequence[str], expected_inputs: Sequence[str],
                   expected_outputs: Sequence[str], where: str) -> None:
    """HiftError naming what differs when an engine's inputs are not exactly ``expected_inputs`` or
    it lacks one of ``expected_outputs`` (other outputs are allowed and left unread)."""
    unexpected = sorted(set(inputs) - set(expected_inputs))
    missing = [name for name in expected_inputs if name not in inputs]
    missing += [name for name in expected_outputs if name not in outputs]
    if missing or unexpected:
        parts = ([f"lacks {', '.join(missing)}"] if missing else []) + \
                ([f"has unknown inputs {', '.join(unexpected)}"] if unexpected else [])
        raise HiftError(f"{where}: the engine's tensors are not the exported graph's ({'; '.join(parts)})")


class EngineRunner:
    """One engine's execution context with a float32 device buffer per input and output tensor,
    made once and bound by name; :meth:`load` copies an array into an input's buffer, :meth:`run`
    executes on the current CUDA stream and :meth:`fetch` copies outputs back (fresh arrays)."""

    def __init__(self, engine, context, input_mode, device: Union[str, torch.device], where: str = "engine"):
        self.inputs, self.outputs = io_tensors(engine, input_mode)
        self.device, self.where, self.context = torch.device(device), where, context
        self.buffers = {name: torch.empty(shape, dtype=torch.float32, device=self.device)
                        for name, shape in {**self.inputs, **self.outputs}.items()}
        for name, buffer in self.buffers.items():
            if not context.set_tensor_address(name, buffer.data_ptr()):
                raise HiftError(f"{where}: TensorRT refused the buffer of {name}")

    def load(self, name: str, array: np.ndarray) -> None:
        """Copy ``array`` (the input's shape, any float dtype) into the buffer of input ``name``."""
        if tuple(array.shape) != self.inputs[name]:
            raise ValueError(f"{self.where}: {name} has shape {self.inputs[name]}, got {tuple(array.shape)}")
        self.buffers[name].copy_(torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32)))

    def run(self) -> None:
        """Execute the engine on the bound buffers."""
        stream = torch.cuda.current_stream(self.device).cuda_stream if self.device.type == "cuda" else 0
        if not self.context.execute_async_v3(stream):
            raise HiftError(f"{self.where}: TensorRT could not run the engine")

    def fetch(self, names: Sequence[str]) -> Dict[str, np.ndarray]:
        """{name: float32 numpy copy} of these outputs (``.cpu()`` waits for the stream)."""
        return {name: self.buffers[name].cpu().numpy().copy() for name in names}


class TensorRTBackend(TrackerBackend):
    """Runs the template engine once per target and the search engine per frame, each through an
    :class:`EngineRunner`; the template features stay in the search engine's input buffers."""

    name = "tensorrt"

    def __init__(self, template_runner: EngineRunner, search_runner: EngineRunner,
                 feature_origin: Optional[float] = None, feature_stride: int = 8):
        check_bindings(template_runner.inputs, template_runner.outputs, ("template",), FEATURE_NAMES,
                       template_runner.where)
        check_bindings(search_runner.inputs, search_runner.outputs, ("search", *FEATURE_NAMES), OUTPUT_NAMES,
                       search_runner.where)
        self.template_runner, self.search_runner = template_runner, search_runner
        self.feature_origin, self.feature_stride = feature_origin, feature_stride
        self.offers_search_features = all(name in search_runner.outputs for name in SEARCH_FEATURE_NAMES)
        self._buffers: Dict[Tuple[int, int], np.ndarray] = {}
        self._template_set = False

    def _input(self, patch: np.ndarray) -> np.ndarray:
        from hift.deploy.backends import nchw_input

        return nchw_input(self._buffers, patch)

    def template(self, patch: np.ndarray) -> List[np.ndarray]:
        self.template_runner.load("template", self._input(patch))
        self.template_runner.run()
        outputs = self.template_runner.fetch(FEATURE_NAMES)
        return [outputs[name] for name in FEATURE_NAMES]

    def set_template(self, features: Sequence[np.ndarray]) -> None:
        for name, feature in zip(FEATURE_NAMES, features):
            self.search_runner.load(name, feature)
        self._template_set = True

    def predict(self, search_patch: np.ndarray, with_features: bool = False) -> Prediction:
        if not self._template_set:
            raise RuntimeError("set_template() before predict()")
        self.search_runner.load("search", self._input(search_patch))
        self.search_runner.run()
        wanted = OUTPUT_NAMES + (SEARCH_FEATURE_NAMES if with_features and self.offers_search_features else ())
        outputs = self.search_runner.fetch(wanted)
        features = [outputs[name] for name in SEARCH_FEATURE_NAMES] if len(wanted) > len(OUTPUT_NAMES) else None
        return Prediction(*(outputs[name][0] for name in OUTPUT_NAMES), features)


@lru_cache(maxsize=None)
def _logger(trt):
    """The process's one TensorRT logger (warnings and errors), shared by builders and runtimes."""
    return trt.Logger(trt.Logger.WARNING)


def build_engine_bytes(trt, graph_path: Union[str, Path], precision: str = PRECISION) -> bytes:
    """A serialized TensorRT engine of the ONNX graph ``graph_path``, FP16 allowed (``precision``
    ``fp16``) or float32 only (``fp32``)."""
    logger = _logger(trt)
    builder = trt.Builder(logger)
    network = builder.create_network(0)  # explicit batch: the graphs' shapes are fixed
    parser = trt.OnnxParser(network, logger)
    if not parser.parse_from_file(str(graph_path)):
        errors = [str(parser.get_error(index)) for index in range(parser.num_errors)] or ["no reason given"]
        raise HiftError(f"{graph_path}: TensorRT cannot parse the graph ({errors[0].splitlines()[0][:160]})")
    config = builder.create_builder_config()
    config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, WORKSPACE_BYTES)
    if precision == "fp16":
        config.set_flag(trt.BuilderFlag.FP16)
    serialized = builder.build_serialized_network(network, config)
    if serialized is None:
        raise HiftError(f"{graph_path}: TensorRT could not build an engine (its log above says why)")
    return bytes(serialized)


def check_tensorrt_version(version: str) -> None:
    """InputError unless ``version`` is a TensorRT release this backend builds with (10.x: 11
    removed the FP16 builder flag, and builds FP16 only from a graph converted beforehand)."""
    major = version.split(".")[0]
    if not major.isdigit() or int(major) != SUPPORTED_MAJOR:
        raise InputError(f"the tensorrt backend builds FP16 engines with TensorRT {SUPPORTED_MAJOR}.x, "
                         f"found {version}: pip install 'hift-tracker[tensorrt]'")


def tensorrt_runner(trt, graph_path: Path, device: torch.device, precision: str = PRECISION) -> EngineRunner:
    """The :class:`EngineRunner` of ``graph_path``'s engine on ``device``, from the engine cache or
    built (minutes for the search graph) and cached."""
    gpu = f"{torch.cuda.get_device_name(device)} sm{''.join(map(str, torch.cuda.get_device_capability(device)))}"
    path = engine_cache_path(graph_path, gpu, trt.__version__, precision)
    runtime = trt.Runtime(_logger(trt))
    with torch.cuda.device(device):
        engine, _ = load_or_build(path, lambda: build_engine_bytes(trt, graph_path, precision),
                                  runtime.deserialize_cuda_engine)
        context = engine.create_execution_context()
    runner = EngineRunner(engine, context, trt.TensorIOMode.INPUT, device, where=str(graph_path))
    runner.engine, runner.runtime = engine, runtime  # the context needs both alive
    return runner


def tensorrt_backend(template_path: Path, search_path: Path, device: Union[str, torch.device],
                     feature_origin: Optional[float], feature_stride: int) -> TensorRTBackend:
    """The backend of two exported ONNX graphs on ``device`` (checks the extra, the version and the GPU)."""
    trt = require_tensorrt()
    check_tensorrt_version(trt.__version__)
    device = require_cuda(device)
    return TensorRTBackend(tensorrt_runner(trt, Path(template_path), device),
                           tensorrt_runner(trt, Path(search_path), device), feature_origin, feature_stride)


def make_tensorrt_backend(model, device: Union[str, torch.device] = "cuda", threads: Optional[int] = None):
    """``model``'s ONNX graphs (:func:`hift.deploy.backends.exported_model_graphs`: cached, shared
    with the onnxruntime and openvino backends) run with TensorRT on ``device``; ``threads`` is
    unused (the registry's builder signature)."""
    require_tensorrt()
    require_cuda(device)  # both before the export, which takes seconds
    from hift.deploy.backends import exported_model_graphs

    folder, template_path, search_path = exported_model_graphs(model)
    backend = tensorrt_backend(template_path, search_path, device, model.search_feature_origin, model.feature_stride)
    backend.directory = folder
    return backend


def exported_onnx_graphs(directory: Union[str, Path]) -> Tuple[Path, Path, dict]:
    """(template, search, manifest) of a folder ``hift export --format onnx|openvino`` wrote: the
    ONNX graphs its manifest names (TensorRT builds from ONNX, not from OpenVINO's IR). InputError
    naming the manifest or the first missing graph."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    paths = [directory / (manifest.get(branch) or {}).get("file", f"{branch}.onnx") for branch in ("template", "search")]
    for path in paths:
        if not path.is_file():
            raise InputError(f"{path}: not found in the exported folder (the manifest {MANIFEST} names it)")
    return paths[0], paths[1], manifest


def load_exported_tensorrt(directory: Union[str, Path], device: Union[str, torch.device] = "cuda"):
    """(backend, the manifest's tracker parameters or None) of an exported folder, its ONNX graphs
    built into TensorRT engines on ``device`` and placed on the crop as the manifest says."""
    require_tensorrt()
    require_cuda(device)
    template, search, manifest = exported_onnx_graphs(directory)
    backend = tensorrt_backend(template, search, device, manifest.get("search_feature_origin"),
                               manifest.get("feature_stride", 8))
    backend.directory = Path(directory)
    return backend, manifest.get("tracker_params")
