"""``hift bench``: speed of the tracker end to end on a fixed generated sequence.

Measured per frame (``update``), in milliseconds:
- ``crop``: cutting and resizing the search patch (``hift.tracking.crop.crop_patch`` as the tracker
  calls it);
- ``backbone``: the search branch's feature extraction;
- ``head``: correlation with the template + transformer + heads (and, for the ONNX backends, whose
  search graph runs both in one call, the part of that call that is not the backbone, see below);
- ``post``: the rest of ``update``: conversion of the outputs, box decoding, scores, penalties,
  window, size update.

The end-to-end ``fps`` is frames / total ``update`` time (init excluded: it runs once per target).
``gflop_per_frame`` is counted with ``torch.utils.flop_counter.FlopCounterMode`` on the eager model
(search branch + head; convolutions and matrix products, 2 FLOP per multiply-add);
``achieved_gflops`` = GFLOP per frame x fps; ``peak_gflops`` is the best rate of a 2048^3 fp32
matrix product timed in the same run with the same threads.

Other engineers share the 2 cores of the development machines: every timing is repeated
(``repeats``) and the best and the median are reported.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import torch

STAGES = ("crop", "backbone", "head", "post")


# ---------------------------------------------------------------------------------------------
# The fixed sequence


def _fallback_sequence(num_frames: int, size: Tuple[int, int], seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """A small deterministic sequence: a textured box moving over a textured background."""
    import cv2

    rng = np.random.default_rng(seed)
    height, width = size
    background = cv2.resize(rng.integers(0, 256, (height // 8, width // 8, 3), dtype=np.uint8), (width, height))
    target = cv2.resize(rng.integers(0, 256, (8, 8, 3), dtype=np.uint8), (48, 36), interpolation=cv2.INTER_NEAREST)
    frames, boxes = [], []
    for t in range(num_frames):
        x = int(width / 2 - 24 + 0.3 * width * np.sin(t / 15))
        y = int(height / 2 - 18 + 0.25 * height * np.sin(t / 23))
        frame = background.copy()
        frame[y:y + 36, x:x + 48] = target
        frames.append(frame)
        boxes.append((x, y, 48, 36))
    return np.stack(frames), np.array(boxes, dtype=np.float64)


def bench_sequence(num_frames: int, size: Tuple[int, int] = (360, 640), seed: int = 5) -> Tuple[np.ndarray, np.ndarray, str]:
    """Frames (N, H, W, 3) uint8, ground truth (N, 4), and the generator's name."""
    try:
        from hift.data.synthetic import make_sequence
    except ImportError:
        frames, boxes = _fallback_sequence(num_frames, size, seed)
        return frames, boxes, "hift.deploy.bench fallback generator"
    frames, boxes = make_sequence(seed, num_frames, size)
    return frames, np.asarray(boxes, dtype=np.float64), f"hift.data.synthetic.make_sequence(seed={seed})"


# ---------------------------------------------------------------------------------------------
# Counting and peak


def count_gflop_per_frame(model: torch.nn.Module, instance_size: int = 287, exemplar_size: int = 127) -> float:
    """GFLOP of one search step (backbone on the search crop + correlation, transformer, heads)."""
    from torch.utils.flop_counter import FlopCounterMode

    device = next(model.parameters()).device
    model = model.eval()
    with torch.inference_mode():
        template = model.extract(torch.zeros(1, 3, exemplar_size, exemplar_size, device=device))
        with FlopCounterMode(display=False) as counter:
            model.head_forward(model.extract(torch.zeros(1, 3, instance_size, instance_size, device=device)), template)
    return counter.get_total_flops() / 1e9


def gemm_peak_gflops(size: int = 2048, repeats: int = 5) -> float:
    """Best fp32 GFLOP/s of a ``size``^3 matrix product with the current torch thread count."""
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=generator)
    b = torch.randn(size, size, generator=generator)
    out = torch.empty(size, size)
    torch.mm(a, b, out=out)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b, out=out)
        best = min(best, time.perf_counter() - start)
    return 2 * size ** 3 / best / 1e9


# ---------------------------------------------------------------------------------------------
# Stage timing


class _StageClock:
    def __init__(self):
        self.seconds = {name: 0.0 for name in STAGES}
        self.frames = 0

    def reset(self):
        self.seconds = {name: 0.0 for name in STAGES}
        self.frames = 0


class _TimedBackend:
    """Wraps a backend: times ``predict`` and, where the backend can be split, its backbone part."""

    def __init__(self, backend, clock: _StageClock):
        self.backend = backend
        self.clock = clock
        self.network_seconds = 0.0

    def set_template(self, patch):
        self.backend.set_template(patch)

    def predict(self, patch):
        start = time.perf_counter()
        split = getattr(self.backend, "predict_stages", None)
        if split is not None:
            outputs, backbone_seconds = split(patch)
        else:
            outputs = self.backend.predict(patch)
            backbone_seconds = None
        elapsed = time.perf_counter() - start
        self.network_seconds += elapsed
        if backbone_seconds is None:
            backbone_seconds = elapsed * getattr(self.backend, "backbone_share", 0.0)
        self.clock.seconds["backbone"] += backbone_seconds
        self.clock.seconds["head"] += elapsed - backbone_seconds
        return outputs


@contextlib.contextmanager
def _timed_crop(clock: _StageClock):
    """Time the tracker's own crop calls (the module attribute it looks up at call time)."""
    import hift.tracking.tracker as tracker_module

    original = tracker_module.crop_patch

    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            clock.seconds["crop"] += time.perf_counter() - start

    tracker_module.crop_patch = timed
    try:
        yield
    finally:
        tracker_module.crop_patch = original


# Split-capable wrappers for the two PyTorch backends -------------------------------------------


class _EagerStages:
    """The eager TorchBackend's predict, in two timed halves (same calls as TorchBackend.predict)."""

    def __init__(self, torch_backend):
        self.inner = torch_backend

    def set_template(self, patch):
        self.inner.set_template(patch)

    def predict(self, patch):
        return self.inner.predict(patch)

    @torch.inference_mode()
    def predict_stages(self, patch):
        model = self.inner.model
        start = time.perf_counter()
        features = model.extract(self.inner._tensor(patch))
        backbone = time.perf_counter() - start
        outputs = model.head_forward(features, self.inner.template_features)
        return tuple(outputs[k][0].float().cpu().numpy() for k in ("cls1", "cls2", "loc")), backbone


class _FusedStages:
    def __init__(self, fused_backend):
        self.inner = fused_backend

    def set_template(self, patch):
        self.inner.set_template(patch)

    def predict(self, patch):
        return self.inner.predict(patch)

    def predict_stages(self, patch):
        network = self.inner.network
        with torch.inference_mode():
            start = time.perf_counter()
            features = network.extract(network.patch_tensor(patch))
            backbone = time.perf_counter() - start
            outputs = network.head_forward(features)
        if outputs["loc"].device.type != "cpu":
            outputs = {k: v.cpu() for k, v in outputs.items()}
        return tuple(outputs[k][0].numpy() for k in ("cls1", "cls2", "loc")), backbone


def _stage_capable(backend):
    from hift.deploy.backends import FusedBackend
    from hift.tracking.tracker import TorchBackend

    if isinstance(backend, TorchBackend):
        return _EagerStages(backend)
    if isinstance(backend, FusedBackend):
        return _FusedStages(backend)
    return backend


# ---------------------------------------------------------------------------------------------
# Runs


@dataclass
class RunTiming:
    fps: float
    stages_ms: Dict[str, float]
    boxes: List[Tuple[float, float, float, float]] = field(default_factory=list)
    cpu_ms_per_frame: float = float("nan")  # process CPU time (all threads) per update


def time_tracker(make_tracker, frames: np.ndarray, init_box, split_stages: bool = True) -> RunTiming:
    """Init on frame 0, update on the rest; fps over the updates, per-stage means in ms.

    ``split_stages=False`` times the plain tracker (no wrapper): the clean end-to-end number."""
    from hift.tracking.tracker import HiFTTracker

    clock = _StageClock()
    tracker: HiFTTracker = make_tracker()
    if split_stages:
        tracker.backend = _TimedBackend(_stage_capable(tracker.backend), clock)
    boxes = []
    with (_timed_crop(clock) if split_stages else contextlib.nullcontext()):
        tracker.init(frames[0], init_box)
        clock.reset()
        total = 0.0
        cpu_start = time.process_time()
        for frame in frames[1:]:
            start = time.perf_counter()
            box, _ = tracker.update(frame)
            total += time.perf_counter() - start
            boxes.append(box)
        cpu = time.process_time() - cpu_start
    updates = len(frames) - 1
    stages = {}
    if split_stages:
        stages = {name: 1e3 * clock.seconds[name] / updates for name in ("crop", "backbone", "head")}
        stages["post"] = max(0.0, 1e3 * total / updates - sum(stages.values()))
    return RunTiming(updates / total, stages, boxes, 1e3 * cpu / updates)


def time_peer(frames: np.ndarray, init_box, make_peer) -> float:
    """fps of a peer tracker (``make_peer()``: init/update) over the updates of the same sequence."""
    tracker = make_peer()
    tracker.init(frames[0], init_box)
    start = time.perf_counter()
    for frame in frames[1:]:
        tracker.update(frame)
    return (len(frames) - 1) / (time.perf_counter() - start)


def summarize(values: List[float]) -> Dict[str, float]:
    return {"best": max(values), "median": statistics.median(values), "runs": values}


# ---------------------------------------------------------------------------------------------
# onnxruntime: the search graph runs backbone and head in one call; split it with a profile


def onnx_backbone_share(search_path: Path, feeds: Dict[str, np.ndarray], threads: int, runs: int = 3) -> float:
    """Fraction of the search graph's node time spent in backbone nodes, from onnxruntime's own
    profile (node names keep the PyTorch module path, ``/model/backbone/...``)."""
    import json
    import tempfile

    import onnxruntime as ort

    from hift.deploy.backends import session_options

    options = session_options(threads)
    with tempfile.TemporaryDirectory(prefix="hift_profile_") as folder:
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(folder) / "search")
        session = ort.InferenceSession(str(search_path), options, providers=["CPUExecutionProvider"])
        session.run(None, feeds)  # warm-up, not counted below
        for _ in range(runs):
            session.run(None, feeds)
        events = json.loads(Path(session.end_profiling()).read_text())
    backbone = other = 0.0
    warm_up_done = False
    for event in events:
        if event.get("cat") == "Session" and event.get("name") == "model_run":
            warm_up_done = True
        if event.get("cat") != "Node" or not str(event.get("name", "")).endswith("_kernel_time"):
            continue
        if not warm_up_done:
            continue
        if "/backbone/" in event["name"]:
            backbone += event["dur"]
        else:
            other += event["dur"]
    total = backbone + other
    return backbone / total if total > 0 else 0.0


class _Capture:
    def __init__(self, inner):
        self.inner = inner
        self.template = self.search = None

    def set_template(self, patch):
        self.template = patch.copy()
        self.inner.set_template(patch)

    def predict(self, patch):
        self.search = patch.copy()
        return self.inner.predict(patch)


class _OnnxStages:
    """OnnxRuntimeBackend with the backbone share of each search call from a profile."""

    def __init__(self, backend, share: float):
        self.inner = backend
        self.backbone_share = share

    def set_template(self, patch):
        self.inner.set_template(patch)

    def predict(self, patch):
        return self.inner.predict(patch)


# ---------------------------------------------------------------------------------------------
# The whole benchmark


def load_bench_model(weights: Optional[str], backbone: Optional[str] = None):
    """(model, description): --weights; else random weights of ``backbone`` when one is named;
    else the shipped default model; else random weights of the published AlexNet HiFT."""
    from hift.io.checkpoint import default_weights_path, load_model
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    if weights:
        return load_model(weights), str(weights)
    default = default_weights_path() if backbone is None else None
    if default is not None:
        return load_model(default), f"shipped default model ({default.name})"
    backbone = backbone or "alexnet"
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone=backbone)).eval()
    return model, f"random weights of the published architecture ({backbone} backbone; no checkpoint given or shipped)"


def run_bench(weights: Optional[str] = None, backend: str = "fused", device: str = "cpu", frames: int = 100,
              repeats: int = 3, backbone: Optional[str] = None, peer: Optional[Tuple[str, Callable]] = None,
              threads: Optional[int] = None) -> dict:
    """Run the benchmark; returns the result dict (the JSON schema plus details)."""
    from hift.deploy.backends import make_backend
    from hift.tracking.tracker import HiFTTracker, resolve_device

    threads = threads or torch.get_num_threads()
    torch_device = resolve_device(device)
    model, weights_description = load_bench_model(weights, backbone)
    model = model.to(torch_device).eval()
    sequence, ground_truth, generator = bench_sequence(frames + 1)
    init_box = tuple(float(v) for v in ground_truth[0])

    peak = gemm_peak_gflops() if torch_device.type == "cpu" else float("nan")
    gflop = count_gflop_per_frame(model)
    tracker_backend = make_backend(backend, model, torch_device)
    if backend in ("onnxruntime", "int8"):
        inner = tracker_backend
        capture = _Capture(inner)  # the template and search patches of one real update, for the profile
        tracker = HiFTTracker(backend=capture)
        tracker.init(sequence[0], init_box)
        tracker.update(sequence[1])
        features = inner.template_session.run(inner.feature_names,
                                              {inner.template_input: inner._input(capture.template).copy()})
        feeds = {inner.search_input: inner._input(capture.search).copy(), **dict(zip(inner.feature_names, features))}
        staged_backend = _OnnxStages(inner, onnx_backbone_share(inner.search_path, feeds, threads))
    else:
        staged_backend = tracker_backend

    def plain_tracker():
        return HiFTTracker(backend=tracker_backend)

    def staged_tracker():
        return HiFTTracker(backend=staged_backend)

    warm = min(len(sequence), 4)
    time_tracker(plain_tracker, sequence[:warm], init_box, split_stages=False)
    clean, staged = [], []
    for _ in range(repeats):
        clean.append(time_tracker(plain_tracker, sequence, init_box, split_stages=False))
        staged.append(time_tracker(staged_tracker, sequence, init_box, split_stages=True))
    fps_runs = [run.fps for run in clean]
    best_staged = min(staged, key=lambda run: sum(run.stages_ms.values()))
    fps = max(fps_runs)
    result = {
        "backend": backend,
        "threads": threads,
        "fps": fps,
        "stages_ms": best_staged.stages_ms,
        "gflop_per_frame": gflop,
        "achieved_gflops": gflop * fps,
        "peak_gflops": peak,
        "fps_median": statistics.median(fps_runs),
        "fps_runs": fps_runs,
        # CPU time of this process per update (all threads; with one thread, close to the latency
        # on an idle core even when other work shares the machine)
        "cpu_ms_per_frame": min(run.cpu_ms_per_frame for run in clean),
        "stages_ms_runs": [run.stages_ms for run in staged],
        "frames": frames,
        "repeats": repeats,
        "device": str(torch_device),
        "weights": weights_description,
        "sequence": f"{generator}, {sequence.shape[2]}x{sequence.shape[1]}, {frames} updates",
    }
    if peer is not None:
        name, make_peer = peer
        peer_runs = [time_peer(sequence, init_box, make_peer) for _ in range(repeats)]
        result["peer"] = {"name": name, "fps": max(peer_runs), "fps_median": statistics.median(peer_runs),
                          "fps_runs": peer_runs}
    return result


def format_report(result: dict) -> str:
    stages = result["stages_ms"]
    lines = [
        f"hift bench: backend {result['backend']}, {result['threads']} threads, {result['device']}; "
        f"weights: {result['weights']}",
        f"  sequence: {result['sequence']}; {result['repeats']} timed runs (best / median; other load on the "
        f"machine inflates times)",
        "  stage latency (ms/frame): " + ", ".join(f"{name} {stages[name]:.2f}" for name in STAGES)
        + f"  (sum {sum(stages.values()):.1f})",
        f"  GFLOP per frame {result['gflop_per_frame']:.2f}; achieved {result['achieved_gflops']:.1f} GFLOP/s "
        f"of a {result['peak_gflops']:.1f} GFLOP/s fp32 GEMM peak measured now",
        f"  CPU time {result['cpu_ms_per_frame']:.1f} ms per frame (all threads of this process)",
    ]
    if "peer" in result:
        peer = result["peer"]
        lines.append(f"  peer {peer['name']}: {peer['fps']:.1f} FPS best, {peer['fps_median']:.1f} median")
    lines.append(f"hift bench: {result['fps']:.1f} FPS end to end (best of {result['repeats']}; median "
                 f"{result['fps_median']:.1f})")
    return "\n".join(lines)


def write_json(path, result: dict) -> None:
    import json

    from hift.io.atomic import write_text_atomic

    write_text_atomic(path, json.dumps(result, indent=2) + "\n")
