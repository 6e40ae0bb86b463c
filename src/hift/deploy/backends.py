"""Tracker backends: objects with ``set_template(patch)`` and ``predict(patch) -> (cls1, cls2, loc)``.

- ``fused``: :class:`hift.deploy.fuse.FusedHiFT`, the exact fast path (the default of ``hift``);
- ``onnxruntime``: the two exported ONNX graphs (template branch; search branch + head) run by
  onnxruntime in float32 (needs the ``onnx`` extra);
- ``int8``: the same graphs after post-training static int8 quantization (opt-in: it changes the
  arithmetic; see :mod:`hift.deploy.quantize`).

Patches are uint8 (H, W, 3) BGR; outputs are float32 numpy arrays (2, h, w), (1, h, w), (4, h, w).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Optional, Tuple, Union

import numpy as np
import torch

from hift.deploy.onnx_export import LAYOUT_VERSION, SEARCH_FEATURE_NAMES
from hift.errors import HiftError, InputError

BACKENDS = ("eager", "fused", "onnxruntime", "int8")
DEFAULT_BACKEND = "fused"


class FusedBackend:
    """Exact fast path: BN folded, NNPACK/oneDNN convolutions, template kernels kept per target."""

    name = "fused"

    def __init__(self, model: torch.nn.Module, device: Union[str, torch.device] = "cpu"):
        from hift.deploy.fuse import FusedHiFT

        self.network = FusedHiFT(model, torch.device(device))
        self.feature_origin = model.search_feature_origin  # crop pixel of search feature cell 0

    def set_template(self, template_patch: np.ndarray) -> None:
        self.first_template_features = self.network.template_features(template_patch)
        self.network.set_template_features(self.first_template_features)

    def blend_template(self, template_patch: np.ndarray, weight: float) -> None:
        """Template = (1 - weight) x the first template's features + weight x ``template_patch``'s."""
        latest = self.network.template_features(template_patch)
        self.network.set_template_features([(1 - weight) * first + weight * new
                                            for first, new in zip(self.first_template_features, latest)])

    def features(self, patch: np.ndarray):
        """Backbone features (high, middle, low) of a crop."""
        with torch.inference_mode():
            return self.network.extract(self.network.patch_tensor(patch))

    def predict(self, search_patch: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.search_features = self.features(search_patch)
        with torch.inference_mode():
            outputs = self.network.head_forward(self.search_features)
        if outputs["loc"].device.type != "cpu":
            outputs = {k: v.cpu() for k, v in outputs.items()}
        return tuple(outputs[k][0].numpy() for k in ("cls1", "cls2", "loc"))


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
    (default: torch's thread count, so ``--threads`` governs both), sequential execution."""
    ort = _require_onnxruntime()
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = int(threads or torch.get_num_threads())
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3
    return options


class OnnxRuntimeBackend:
    """Runs the template graph once per target and the search graph per frame with onnxruntime.

    The template features stay as onnxruntime values between frames (no numpy round trip), bound
    with an IOBinding together with the reused search input buffer."""

    name = "onnxruntime"
    feature_origin = None  # crop pixel of search feature cell 0; make_onnx_backend sets the model's

    def __init__(self, template_path: Union[str, Path], search_path: Union[str, Path], threads: Optional[int] = None,
                 providers=None):
        ort = _require_onnxruntime()
        options = session_options(threads)
        providers = providers or ["CPUExecutionProvider"]
        try:
            self.template_session = ort.InferenceSession(str(template_path), options, providers=providers)
            self.search_session = ort.InferenceSession(str(search_path), options, providers=providers)
        except Exception as error:  # onnxruntime raises its own exception types
            raise HiftError(f"{search_path}: onnxruntime cannot load the graph ({str(error).splitlines()[0][:160]})") from None
        self.template_path, self.search_path = Path(template_path), Path(search_path)
        self.feature_names = [o.name for o in self.template_session.get_outputs()]
        self.output_names = [o.name for o in self.search_session.get_outputs()]
        if all(name in self.output_names for name in SEARCH_FEATURE_NAMES):
            # graphs of layout version 1 lack the search levels: no online filter with them
            self.features = self._features
        self.search_input = self.search_session.get_inputs()[0].name
        self.template_input = self.template_session.get_inputs()[0].name
        self._buffers = {}
        self._binding = None

    def _input(self, patch: np.ndarray) -> np.ndarray:
        height, width = patch.shape[:2]
        buffer = self._buffers.get((height, width))
        if buffer is None:
            buffer = self._buffers[(height, width)] = np.empty((1, 3, height, width), np.float32)
        np.copyto(buffer[0], patch.transpose(2, 0, 1), casting="unsafe")
        return buffer

    def set_template(self, template_patch: np.ndarray) -> None:
        ort = _require_onnxruntime()
        features = self.template_session.run_with_ort_values(
            self.feature_names, {self.template_input: ort.OrtValue.ortvalue_from_numpy(self._input(template_patch))})
        self._first_features = features  # OrtValues; read back only if the template is blended
        self._bind_template(features)

    def blend_template(self, template_patch: np.ndarray, weight: float) -> None:
        """Template = (1 - weight) x the first template's features + weight x ``template_patch``'s."""
        ort = _require_onnxruntime()
        latest = self.template_session.run(self.feature_names, {self.template_input: self._input(template_patch)})
        # the bound values view these arrays: keep them alive while they are bound
        self._blended = [((1 - weight) * first.numpy() + weight * new).astype(np.float32)
                         for first, new in zip(self._first_features, latest)]
        self._bind_template([ort.OrtValue.ortvalue_from_numpy(array) for array in self._blended])

    def _bind_template(self, features) -> None:
        self._binding = self.search_session.io_binding()
        for name, value in zip(self.feature_names, features):
            self._binding.bind_ortvalue_input(name, value)
        for name in self.output_names:
            self._binding.bind_output(name, "cpu")

    def predict(self, search_patch: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._binding is None:
            raise RuntimeError("set_template() before predict()")
        buffer = self._input(search_patch)
        self._binding.bind_cpu_input(self.search_input, buffer)
        self.search_session.run_with_iobinding(self._binding)
        outputs = dict(zip(self.output_names, self._binding.copy_outputs_to_cpu()))
        self.search_features = [outputs[name] for name in SEARCH_FEATURE_NAMES if name in outputs]
        return tuple(outputs[k][0] for k in ("cls1", "cls2", "loc"))

    def _features(self, patch: np.ndarray):
        """Backbone levels of a search-sized crop (runs the search graph; the template must be set)."""
        self.predict(patch)
        return self.search_features


def _onnx_cache_dir() -> Path:
    root = os.environ.get("HIFT_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "hift")
    return Path(root) / "onnx"


def model_fingerprint(model: torch.nn.Module) -> str:
    """Hex digest of the model's config and weights (names the cached ONNX/int8 graphs)."""
    import hashlib

    digest = hashlib.sha1()
    digest.update(repr(getattr(model, "config", None)).encode())
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def make_onnx_backend(model: torch.nn.Module, int8: bool = False, directory: Optional[Union[str, Path]] = None,
                      threads: Optional[int] = None, calibration_frames: Optional[int] = None):
    """Export ``model`` to ONNX (and quantize it when ``int8``) in ``directory`` and load it into an
    :class:`OnnxRuntimeBackend`. Without ``directory`` the graphs are cached under
    ``$HIFT_CACHE/onnx/<model fingerprint>`` (default ``~/.cache/hift``), so that quantization
    (about half a minute) runs once per model."""
    from hift.deploy.onnx_export import export_onnx

    _require_onnxruntime()
    cached = directory is None
    if cached:
        directory = _onnx_cache_dir() / f"{model_fingerprint(model)}-v{LAYOUT_VERSION}"
    directory = Path(directory)
    template_path, search_path = directory / "template.onnx", directory / "search.onnx"
    int8_path = directory / "search_int8.onnx"
    if not (cached and template_path.is_file() and search_path.is_file()):
        try:
            paths = export_onnx(model, directory)
        except InputError:
            if not cached:
                raise
            directory = Path(tempfile.mkdtemp(prefix="hift_onnx_"))  # cache folder not writable
            template_path, search_path, int8_path = (directory / "template.onnx", directory / "search.onnx",
                                                     directory / "search_int8.onnx")
            paths = export_onnx(model, directory)
        template_path, search_path = paths["template"], paths["search"]
    if int8:
        if not (cached and int8_path.is_file()):
            from hift.deploy.quantize import quantize_search_graph

            quantize_search_graph(model, search_path, int8_path, template_path=template_path,
                                  frames=calibration_frames)
        search_path = int8_path
    backend = OnnxRuntimeBackend(template_path, search_path, threads)
    backend.name = "int8" if int8 else "onnxruntime"
    backend.feature_origin = model.search_feature_origin
    backend.directory = directory
    return backend


def make_backend(name: str, model: torch.nn.Module, device: Union[str, torch.device] = "cpu"):
    """The backend called ``name`` (fused, onnxruntime, int8; eager is the model itself in PyTorch)."""
    device = torch.device(device)
    if name == "eager":
        from hift.tracking.tracker import TorchBackend

        return TorchBackend(model, str(device))
    if name == "fused":
        from hift.deploy.fuse import FusedHiFT

        try:
            FusedHiFT.check_supported(model)
        except ValueError as error:
            # fused is the default: a model it does not cover runs eagerly (same arithmetic)
            import warnings

            warnings.warn(f"{error}; running it in eager PyTorch", stacklevel=2)
            from hift.tracking.tracker import TorchBackend

            return TorchBackend(model, str(device))
        return FusedBackend(model, device)
    if name in ("onnxruntime", "int8"):
        if device.type != "cpu":
            raise InputError(f"the {name} backend runs on the CPU only here (use --device cpu)")
        return make_onnx_backend(model, int8=name == "int8")
    raise InputError(f"unknown backend {name!r} (known: {', '.join(BACKENDS)})")
