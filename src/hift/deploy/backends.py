"""The tracker backends (:class:`hift.tracking.backend.TrackerBackend`), all running the network
that ``hift.models`` defines:

- ``eager``: the model in plain PyTorch;
- ``fused``: the same model prepared for speed (:mod:`hift.deploy.fuse`), the default of ``hift``;
- ``onnxruntime``: the two exported ONNX graphs (template branch; search branch + head) run by
  onnxruntime in float32 (needs the ``onnx`` extra);
- ``int8``: the same graphs after post-training static int8 quantization (opt-in: it changes the
  arithmetic; see :mod:`hift.deploy.quantize`).

Each implements the contract of :mod:`hift.tracking.backend` (numpy in, numpy out). The eager
backend itself lives in :mod:`hift.tracking.eager`; :data:`BACKEND_BUILDERS` names them all.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np
import torch

from hift.deploy.onnx_export import LAYOUT_VERSION, SEARCH_FEATURE_NAMES
from hift.errors import HiftError, InputError
from hift.tracking.backend import Prediction, TrackerBackend
from hift.tracking.eager import EagerBackend


class FusedBackend(EagerBackend):
    """The same network prepared for speed by :func:`hift.deploy.fuse.inference_copy`: BatchNorm
    folded, fast pooling, each convolution's algorithm measured at the first search crop of each
    size and the head then run as a frozen TorchScript trace (:func:`hift.deploy.fuse.trace_head`;
    ``tune=False``: direct kernels, no trace); crops converted into a reused float buffer."""

    name = "fused"

    def __init__(self, model: torch.nn.Module, device: Union[str, torch.device] = "cpu", tune: bool = True):
        from hift.deploy.fuse import inference_copy

        super().__init__(inference_copy(model, device), device)
        self.template_model = model.to(self.device).eval()
        self.feature_origin = model.search_feature_origin
        self.tune = tune
        self.conv_algorithms: List[dict] = []  # what tuning chose, one entry per layer and input size
        self._tuned_sizes = set()
        self._traced_heads: Dict[tuple, object] = {}  # search feature shapes -> fuse.trace_head or None
        self._input_buffers: Dict[Tuple[int, int], torch.Tensor] = {}
        self.startup_seconds = 0.0  # spent tuning and tracing (start-up, not frame time)

    def _tensor(self, patch: np.ndarray) -> torch.Tensor:
        """uint8 (H, W, 3) BGR -> (1, 3, H, W) float32 view of a reused channels_last buffer."""
        height, width = patch.shape[:2]
        buffer = self._input_buffers.get((height, width))
        if buffer is None:
            buffer = torch.empty((1, height, width, 3), dtype=torch.float32, device=self.device)
            self._input_buffers[(height, width)] = buffer
        buffer[0].copy_(torch.from_numpy(np.ascontiguousarray(patch)))  # uint8 -> float32, host -> device
        return buffer.permute(0, 3, 1, 2)

    def _template_levels(self, patch: np.ndarray):
        # once per target, by the network as it is (BatchNorm unfolded, direct kernels): an error
        # there would be a bias shared by every frame, unlike the per-frame rounding of the search
        return self.template_model.extract(EagerBackend._tensor(self, patch))

    def _tune_for(self, search_patch: np.ndarray) -> None:
        size = search_patch.shape[:2]
        if not self.tune or size in self._tuned_sizes or self.device.type != "cpu":
            return
        if self.template_features is None:
            raise RuntimeError("set_template() before the first search crop (tuning times the head too)")
        from hift.deploy.fuse import StartupNotice, cached_trace_head, tune_convolutions

        start = time.perf_counter()
        image, notice = self._tensor(search_patch), StartupNotice()  # one line when anything is measured
        self.conv_algorithms = tune_convolutions(self.model, image, self.template_features, notice=notice)
        self._tuned_sizes.add(size)
        with torch.inference_mode():
            features = self.model.extract(image)
        self._traced_heads[_shapes(features)] = cached_trace_head(self.model, features, self.template_features,
                                                                  notice=notice)
        self.startup_seconds += time.perf_counter() - start

    def _head(self, features) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        traced = self._traced_heads.get(_shapes(features))
        return super()._head(features) if traced is None else traced(*features, *self.template_features)

    # tuning runs outside inference mode (the trace it makes is used in inference mode after)
    def features(self, search_patch: np.ndarray):
        self._tune_for(search_patch)
        return super().features(search_patch)

    def predict(self, search_patch: np.ndarray, with_features: bool = False):
        if self.template_features is None:
            raise RuntimeError("set_template() before predict()")
        with self.timer.stage("tuning"):
            self._tune_for(search_patch)
        return super().predict(search_patch, with_features)


def _shapes(tensors) -> tuple:
    return tuple(tuple(tensor.shape) for tensor in tensors)


def _require_onnxruntime():
    try:
        import onnxruntime  # noqa: F401
        import onnx  # noqa: F401
    except ImportError:
        raise InputError("the onnxruntime and int8 backends need the 'onnx' extra: pip install 'hift-tracker[onnx]'") from None
    import onnxruntime

    return onnxruntime


def session_options(threads: Optional[int] = None):
    """onnxruntime session options: all graph optimisations, ``threads`` intra-op threads
    (default: torch's thread count, so ``--threads`` governs both), sequential execution, no
    spinning (shared 2-core EPYC, search step: 65 against 97 ms alone, 195 against 280 beside two
    busy processes)."""
    ort = _require_onnxruntime()
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = int(threads or torch.get_num_threads())
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3
    # idle pool threads sleep instead of spinning: beside other processes spinning threads starve them
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


class OnnxRuntimeBackend(TrackerBackend):
    """Runs the template graph once per target and the search graph per frame with onnxruntime.

    The graphs are those :func:`hift.deploy.onnx_export.export_onnx` writes: the search graph
    also outputs the crop's backbone levels (``SEARCH_FEATURE_NAMES``). ``feature_origin`` and
    ``feature_stride`` place them on the crop (the model's, or the exported folder's manifest).
    The template features are bound once per ``set_template`` with an IOBinding, together with
    the reused search input buffer."""

    name = "onnxruntime"
    offers_search_features = True

    def __init__(self, template_path: Union[str, Path], search_path: Union[str, Path], threads: Optional[int] = None,
                 providers=None, *, feature_origin: Optional[float] = None, feature_stride: int = 8,
                 directory: Optional[Union[str, Path]] = None):
        ort = _require_onnxruntime()
        options = session_options(threads)
        providers = providers or ["CPUExecutionProvider"]
        try:
            self.template_session = ort.InferenceSession(str(template_path), options, providers=providers)
            self.search_session = ort.InferenceSession(str(search_path), options, providers=providers)
        except Exception as error:  # onnxruntime raises its own exception types
            raise HiftError(f"{search_path}: onnxruntime cannot load the graph ({str(error).splitlines()[0][:160]})") from None
        self.template_path, self.search_path = Path(template_path), Path(search_path)
        self.directory = Path(directory) if directory is not None else self.search_path.parent
        self.feature_origin, self.feature_stride = feature_origin, int(feature_stride)
        self.feature_names = [o.name for o in self.template_session.get_outputs()]
        self.output_names = [o.name for o in self.search_session.get_outputs()]
        missing = [name for name in ("cls1", "cls2", "loc", *SEARCH_FEATURE_NAMES) if name not in self.output_names]
        if missing:
            raise InputError(f"{search_path}: the search graph lacks the outputs {', '.join(missing)} "
                             "(graphs of `hift export --format onnx` have them)")
        self.search_input = self.search_session.get_inputs()[0].name
        self.template_input = self.template_session.get_inputs()[0].name
        self._buffers = {}
        self._binding = None
        self._bound = None  # the template arrays the binding views: kept alive while bound

    def _input(self, patch: np.ndarray) -> np.ndarray:
        return nchw_input(self._buffers, patch)

    def template(self, patch: np.ndarray) -> List[np.ndarray]:
        return [np.asarray(level, dtype=np.float32) for level in
                self.template_session.run(self.feature_names, {self.template_input: self._input(patch)})]

    def set_template(self, features) -> None:
        ort = _require_onnxruntime()
        self._bound = [np.ascontiguousarray(level, dtype=np.float32) for level in features]
        self._binding = self.search_session.io_binding()
        for name, array in zip(self.feature_names, self._bound):
            self._binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(array))
        for name in self.output_names:
            self._binding.bind_output(name, "cpu")

    def predict(self, search_patch: np.ndarray, with_features: bool = False) -> Prediction:
        if self._binding is None:
            raise RuntimeError("set_template() before predict()")
        self._binding.bind_cpu_input(self.search_input, self._input(search_patch))
        self.search_session.run_with_iobinding(self._binding)
        outputs = dict(zip(self.output_names, self._binding.copy_outputs_to_cpu()))
        features = [outputs[name] for name in SEARCH_FEATURE_NAMES] if with_features else None
        return Prediction(outputs["cls1"][0], outputs["cls2"][0], outputs["loc"][0], features)


class Int8Backend(OnnxRuntimeBackend):
    """The same graphs after post-training static int8 quantization of the search graph
    (:mod:`hift.deploy.quantize`); the template graph stays float32."""

    name = "int8"


def nchw_input(buffers: Dict[Tuple[int, int], np.ndarray], patch: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) BGR -> the (1, 3, H, W) float32 buffer of ``buffers`` for that size (made
    once, reused per frame): the graphs' input."""
    height, width = patch.shape[:2]
    buffer = buffers.get((height, width))
    if buffer is None:
        buffer = buffers[(height, width)] = np.empty((1, 3, height, width), np.float32)
    np.copyto(buffer[0], patch.transpose(2, 0, 1), casting="unsafe")
    return buffer


def _onnx_cache_dir() -> Path:
    from hift.deploy.fuse import cache_dir

    return cache_dir() / "onnx"


def model_fingerprint(model: torch.nn.Module) -> str:
    """Hex digest of the model's config and weights (names the cached ONNX/int8 graphs)."""
    from hift.io.checkpoint import state_digest

    return state_digest(model, repr(getattr(model, "config", None)))[:16]


def exported_model_graphs(model: torch.nn.Module, directory: Optional[Union[str, Path]] = None) -> Tuple[Path, Path, Path]:
    """(folder, template graph, search graph) of ``model`` exported to ONNX by
    :func:`hift.deploy.onnx_export.export_onnx`: written into ``directory`` when given, otherwise
    into the cache folder ``$HIFT_CACHE_DIR/onnx/<model fingerprint>-v<layout>`` (default
    ``~/.cache/hift``) once per model and reused after, by every backend that runs the graphs (a
    temporary folder when the cache cannot be written)."""
    from hift.deploy.onnx_export import export_onnx

    if directory is not None:
        paths = export_onnx(model, directory)
        return Path(directory), paths["template"], paths["search"]
    folder = _onnx_cache_dir() / f"{model_fingerprint(model)}-v{LAYOUT_VERSION}"
    template_path, search_path = folder / "template.onnx", folder / "search.onnx"
    if template_path.is_file() and search_path.is_file():
        return folder, template_path, search_path
    try:
        paths = export_onnx(model, folder)
    except InputError:
        folder = Path(tempfile.mkdtemp(prefix="hift_onnx_"))  # cache folder not writable
        paths = export_onnx(model, folder)
    return folder, paths["template"], paths["search"]


def make_onnx_backend(model: torch.nn.Module, int8: bool = False, directory: Optional[Union[str, Path]] = None,
                      threads: Optional[int] = None, calibration_frames: Optional[int] = None):
    """``model``'s ONNX graphs (:func:`exported_model_graphs`; quantized too when ``int8``) in an
    :class:`OnnxRuntimeBackend`. In the cache the int8 graph is kept beside them under a name that
    says how it was quantized, so that quantization (about half a minute) runs once per model."""
    _require_onnxruntime()
    cached = directory is None
    directory, template_path, search_path = exported_model_graphs(model, directory)
    if int8:
        from hift.deploy.quantize import quantization_tag, quantize_search_graph

        # in the cache the name says how it was quantized, so that a graph of other settings is not reused
        int8_path = directory / (f"search_int8_{quantization_tag(model)}.onnx" if cached else "search_int8.onnx")
        if not (cached and int8_path.is_file()):
            quantize_search_graph(model, search_path, int8_path, template_path=template_path,
                                  frames=calibration_frames)
        search_path = int8_path
    backend_class = Int8Backend if int8 else OnnxRuntimeBackend
    return backend_class(template_path, search_path, threads, feature_origin=model.search_feature_origin,
                         feature_stride=model.feature_stride, directory=directory)


def is_exported_folder(path) -> bool:
    """``path`` is a folder ``hift export --format onnx`` wrote (it holds the manifest)."""
    from hift.deploy.onnx_export import MANIFEST

    return Path(path).is_dir() and (Path(path) / MANIFEST).is_file()


def load_exported(directory: Union[str, Path], int8: bool = False, threads: Optional[int] = None):
    """(backend, the manifest's tracker parameters or None) of an exported folder: its graphs run by
    onnxruntime (``search_int8.onnx`` when ``int8``), placed on the crop as the manifest says."""
    from hift.deploy.onnx_export import read_manifest

    directory = Path(directory)
    manifest = read_manifest(directory)
    search = directory / ("search_int8.onnx" if int8 else manifest.get("search", {}).get("file", "search.onnx"))
    template = directory / manifest.get("template", {}).get("file", "template.onnx")
    for path in (template, search):
        if not path.is_file():
            hint = " (hift export --format onnx DIR --int8 writes it)" if int8 and path == search else ""
            raise InputError(f"{path}: not found in the exported folder{hint}")
    backend_class = Int8Backend if int8 else OnnxRuntimeBackend
    backend = backend_class(template, search, threads, feature_origin=manifest.get("search_feature_origin"),
                            feature_stride=manifest.get("feature_stride", 8), directory=directory)
    return backend, manifest.get("tracker_params")
