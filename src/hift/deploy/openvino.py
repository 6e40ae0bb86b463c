"""The ``openvino`` backend: the two graphs of ``hift export --format onnx`` compiled by OpenVINO's
CPU plugin (needs the ``openvino`` extra).

The graphs are the ones :mod:`hift.deploy.onnx_export` writes (template branch; search branch +
head, which also returns the search crop's backbone levels for the online filter), so this
backend computes what the ``onnxruntime`` one does, with another engine: OpenVINO's CPU plugin
fuses the depth-wise blocks of the EfficientNet-Lite0 model (``hift_lite0.pt``) better. Compiled with the
``LATENCY`` hint (one request at a time, as a tracker runs), ``threads`` inference threads
(default: torch's thread count, so ``--threads`` governs every engine) and float32 inference
precision (on CPUs with AMX the plugin would otherwise choose bfloat16, a different arithmetic).

``hift export --format openvino`` writes the graphs' OpenVINO IR (``.xml``/``.bin``) beside them
and names it in the manifest (:func:`export_openvino_ir`); an exported folder with IR is compiled
from the IR, which skips OpenVINO's ONNX conversion (:func:`load_exported_openvino`).

Compiled blobs are cached by OpenVINO (its ``CACHE_DIR``, which keys them by graph, plugin
version and compile settings) under ``$HIFT_CACHE_DIR/openvino/<CPU model>``; the ONNX graphs
themselves share the onnxruntime backend's cache (``$HIFT_CACHE_DIR/onnx/<model fingerprint>``).
Patches are uint8 (H, W, 3) BGR; outputs float32 numpy arrays (2, h, w), (1, h, w), (4, h, w).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from hift.deploy.cpu_load import recent_free_cores, threads_beside_load
from hift.deploy.onnx_export import FEATURE_NAMES, MANIFEST, OUTPUT_NAMES, SEARCH_FEATURE_NAMES, read_manifest
from hift.deploy.signal_stack import signal_stack_kept
from hift.errors import HiftError, InputError
from hift.tracking.backend import Prediction, TrackerBackend


def require_openvino():
    """The ``openvino`` module, or an InputError saying which extra installs it."""
    try:
        import openvino
    except ImportError:
        raise InputError("the openvino backend needs the 'openvino' extra: "
                         "pip install 'hift-tracker[openvino]'") from None
    return openvino


def openvino_available() -> bool:
    """OpenVINO is installed (the ``openvino`` extra)."""
    try:
        require_openvino()
        return True
    except InputError:
        return False


def blob_cache_dir() -> Path:
    """Where OpenVINO keeps compiled blobs: ``$HIFT_CACHE_DIR/openvino/<CPU model>`` (a blob is
    compiled for the CPU's instruction set; OpenVINO's own key holds the rest)."""
    from hift.deploy.tuning_cache import cache_dir, cpu_model

    return cache_dir() / "openvino" / (re.sub(r"[^A-Za-z0-9._-]+", "_", cpu_model()).strip("_") or "cpu")


def compile_settings(threads: Optional[int] = None, free_cores: Optional[float] = None) -> Dict[str, object]:
    """OpenVINO CPU compile settings: latency hint, float32 precision, threads not pinned to cores
    (a pinned thread waits for its own core beside busy programs while another core is free), and
    ``threads`` inference threads (default: torch's thread count), fewer when only ``free_cores``
    cores are free (:func:`hift.deploy.cpu_load.threads_beside_load`: every layer waits for its last
    thread, so beside busy programs one thread keeps more of its speed)."""
    if threads is None:
        import torch

        threads = torch.get_num_threads()
    return {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": threads_beside_load(int(threads), free_cores),
            "INFERENCE_PRECISION_HINT": "f32", "ENABLE_CPU_PINNING": False}


class OpenVinoBackend(TrackerBackend):
    """Runs the template graph once per target and the search graph per frame with OpenVINO.

    The template features stay bound to the search request's inputs between frames; outputs are
    copied out of OpenVINO's buffers, which the next inference reuses."""

    name = "openvino"

    def __init__(self, template_path: Union[str, Path], search_path: Union[str, Path], threads: Optional[int] = None,
                 feature_origin: Optional[float] = None, feature_stride: int = 8, cache: bool = True):
        ov = require_openvino()
        core = ov.Core()
        if cache:
            core.set_property({"CACHE_DIR": str(blob_cache_dir())})
        settings = compile_settings(threads, recent_free_cores())
        self.template_model, self.search_model = (_compile(core, path, settings) for path in (template_path, search_path))
        self.template_path, self.search_path = Path(template_path), Path(search_path)
        self.feature_origin, self.feature_stride = feature_origin, feature_stride
        self.output_names = [output.get_any_name() for output in self.search_model.outputs]
        self.offers_search_features = all(name in self.output_names for name in SEARCH_FEATURE_NAMES)
        self.search_input = self.search_model.inputs[0].get_any_name()
        self._template_request = self.template_model.create_infer_request()
        self._search_request = self.search_model.create_infer_request()
        self._buffers: Dict[Tuple[int, int], np.ndarray] = {}
        self._bound: Optional[List[np.ndarray]] = None

    def _input(self, patch: np.ndarray) -> np.ndarray:
        from hift.deploy.backends import nchw_input

        return nchw_input(self._buffers, patch)

    def _template_outputs(self, patch: np.ndarray) -> List[np.ndarray]:
        """The template graph's three backbone levels of ``patch`` (copies, float32)."""
        results = self._template_request.infer([self._input(patch)])
        by_name = {output.get_any_name(): value for output, value in results.items()}
        return [np.array(by_name[name], dtype=np.float32, copy=True) for name in FEATURE_NAMES]

    def _search_outputs(self, patch: np.ndarray) -> Dict[str, np.ndarray]:
        """{output name: array} of the search graph on ``patch`` with the bound template (copies)."""
        self._search_request.set_tensor(self.search_input, _tensor(self._input(patch)))
        self._search_request.infer()
        return {name: np.array(self._search_request.get_tensor(name).data, dtype=np.float32, copy=True)
                for name in self.output_names}

    def template(self, patch: np.ndarray) -> List[np.ndarray]:
        return self._template_outputs(patch)

    def set_template(self, features: Sequence[np.ndarray]) -> None:
        # the request reads these arrays in place: keep them alive while they are bound
        self._bound = [np.ascontiguousarray(feature, dtype=np.float32) for feature in features]
        for name, feature in zip(FEATURE_NAMES, self._bound):
            self._search_request.set_tensor(name, _tensor(feature))

    def predict(self, search_patch: np.ndarray, with_features: bool = False) -> Prediction:
        if self._bound is None:
            raise RuntimeError("set_template() before predict()")
        outputs = self._search_outputs(search_patch)
        features = [outputs[name] for name in SEARCH_FEATURE_NAMES] if with_features else None
        return Prediction(*(outputs[name][0] for name in OUTPUT_NAMES), features)


def _compile(core, path: Union[str, Path], settings: Dict[str, object]):
    """``path``'s graph (ONNX or IR ``.xml``) compiled for the CPU; HiftError naming it where OpenVINO cannot.

    The calling thread keeps its own alternate signal stack (:mod:`hift.deploy.signal_stack`: the
    plugin's would be unmapped under it when the compiled models are destroyed out of order)."""
    try:
        with signal_stack_kept():
            return core.compile_model(str(path), "CPU", settings)
    except Exception as error:  # OpenVINO raises its own exception types
        raise HiftError(f"{path}: OpenVINO cannot compile the graph ({_first_line(error)})") from None


def _tensor(array: np.ndarray):
    """An OpenVINO tensor sharing ``array``'s memory (no copy)."""
    return require_openvino().Tensor(array, shared_memory=True)


def make_openvino_backend(model, threads: Optional[int] = None, directory: Optional[Union[str, Path]] = None):
    """``model``'s ONNX graphs (:func:`hift.deploy.backends.exported_model_graphs`: cached, shared
    with the onnxruntime backend, or in ``directory``) compiled with OpenVINO."""
    require_openvino()
    from hift.deploy.backends import exported_model_graphs

    folder, template_path, search_path = exported_model_graphs(model, directory)
    backend = OpenVinoBackend(template_path, search_path, threads, feature_origin=model.search_feature_origin,
                              feature_stride=model.feature_stride)
    backend.directory = folder
    return backend


def export_openvino_ir(model, out_dir: Union[str, Path], tracker_params: Optional[dict] = None,
                       onnx_paths: Optional[Dict[str, Path]] = None) -> Dict[str, Path]:
    """Write the two ONNX graphs of :func:`hift.deploy.onnx_export.export_onnx` into ``out_dir``
    (``onnx_paths``: those it already wrote there) and beside them their OpenVINO IR
    (``template.xml``/``.bin``, ``search.xml``/``.bin``, float32 weights), and name the IR in the
    manifest; returns {"template": xml path, "search": xml path}.

    The IR is what OpenVINO reads without its ONNX frontend's conversion; the ONNX graphs stay for
    onnxruntime and for programs without OpenVINO."""
    ov = require_openvino()
    from hift.deploy.onnx_export import export_onnx, record_openvino_ir

    if onnx_paths is None:
        onnx_paths = export_onnx(model, out_dir, tracker_params=tracker_params)
    written, files = {}, {}
    for branch, onnx_path in onnx_paths.items():
        try:
            graph = ov.convert_model(str(onnx_path))
        except Exception as error:  # OpenVINO raises its own exception types
            raise HiftError(f"{onnx_path}: OpenVINO cannot convert the graph ({_first_line(error)})") from None
        written[branch] = _save_ir(ov, graph, onnx_path.with_suffix(".xml"))
        files[branch] = {"xml": written[branch].name, "bin": written[branch].with_suffix(".bin").name}
    record_openvino_ir(out_dir, files, ov.__version__)
    return written


def _save_ir(ov, graph, xml_path: Path) -> Path:
    """Save ``graph`` as ``xml_path`` and its ``.bin`` (float32 weights: OpenVINO would store
    float16 by default), written in a temporary folder beside them and renamed into place, the
    weights first, so that no reader meets an ``.xml`` without its ``.bin``."""
    import os
    import tempfile

    try:
        with tempfile.TemporaryDirectory(prefix=f".{xml_path.stem}-ir-", dir=xml_path.parent) as folder:
            staged = Path(folder) / xml_path.name
            ov.save_model(graph, str(staged), compress_to_fp16=False)
            os.replace(staged.with_suffix(".bin"), xml_path.with_suffix(".bin"))
            os.replace(staged, xml_path)
    except OSError as error:
        raise InputError(f"{xml_path}: cannot write the OpenVINO IR ({error.strerror or error})") from None
    return xml_path


def _first_line(error: Exception) -> str:
    """The first line of ``error``'s message that says something (at most 160 characters; OpenVINO
    begins with ``Exception from <source file>:<line>:`` lines), or the error type's name."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    telling = [line for line in lines if not re.fullmatch(r"Exception from \S+:\d+:", line)]
    return (telling or lines or [type(error).__name__])[0][:160]


def exported_graphs(directory: Union[str, Path], manifest: dict) -> Tuple[Path, Path]:
    """(template, search) graph paths of an exported folder as its manifest names them: the
    OpenVINO IR ``.xml`` files where the manifest names IR (``hift export --format openvino``),
    else the ONNX graphs. InputError naming the first named file (``.xml``, ``.bin`` or ``.onnx``)
    that is missing."""
    directory = Path(directory)
    graphs, needed = [], []
    for branch in ("template", "search"):
        entry = manifest.get(branch) or {}
        ir = entry.get("ir")
        if ir:
            graphs.append(directory / ir.get("xml", f"{branch}.xml"))
            needed += [graphs[-1], directory / ir.get("bin", f"{branch}.bin")]
        else:
            graphs.append(directory / entry.get("file", f"{branch}.onnx"))
            needed.append(graphs[-1])
    for path in needed:
        if not path.is_file():
            raise InputError(f"{path}: not found in the exported folder (the manifest {MANIFEST} names it)")
    return graphs[0], graphs[1]


def load_exported_openvino(directory: Union[str, Path], threads: Optional[int] = None):
    """(backend, the manifest's tracker parameters or None) of a folder ``hift export --format
    onnx|openvino`` wrote: its IR (where the manifest names IR) or ONNX graphs compiled by OpenVINO
    and placed on the crop as the manifest says."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    template, search = exported_graphs(directory, manifest)
    backend = OpenVinoBackend(template, search, threads, feature_origin=manifest.get("search_feature_origin"),
                              feature_stride=manifest.get("feature_stride", 8))
    backend.directory = directory
    return backend, manifest.get("tracker_params")
