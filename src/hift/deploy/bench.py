"""``hift bench``: speed of the tracker end to end on a fixed generated sequence.

What is timed is what ``hift track`` runs: the model's own tracker parameters (the Lite0 model:
online filter and template update), or the published tracker with ``published=True``. Stages,
in milliseconds per update, as the tracker and the backends name them (``hift.tracking.timing``;
nothing is patched):
- ``crop``: cutting and resizing the search patch;
- ``backbone``: the search branch's feature extraction;
- ``head``: correlation with the template + transformer + heads (for the ONNX backends, whose
  search graph runs both in one call, the call is split by onnxruntime's own profile);
- ``locator``, ``template``: the online filter and the template update, where they run;
- ``post``: the rest of ``update``: box decoding, scores, penalties, window, size update.

Every figure is a median over ``repeats`` runs, with the minimum and maximum beside it (other
work on the machine only adds time). ``compare`` times a second backend in the same run,
interleaved run by run, and gives the ratio of the medians. ``gflop_per_frame`` is counted with
``torch.utils.flop_counter.FlopCounterMode`` on the eager model (direct convolutions and matrix
products, 2 FLOP per multiply-add); ``nominal_gflops`` = that count x fps, against
``peak_gflops``, the best rate of a 2048^3 fp32 matrix product, timed before every repeat
between the runs it is compared with (the median of those; a shared machine's speed drifts over
a minute, so one reading at the start would compare two different machines). FFT and
Winograd convolutions do fewer operations than the count assumes, so the nominal rate may pass
the peak. The machine (CPU model, cores, ISA flags, library versions) goes in the result.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import torch

STAGES = ("crop", "backbone", "head", "locator", "template", "post")
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8", "amx_tile")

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
# The machine


def machine_info() -> dict:
    """CPU model, cores, ISA flags and library versions, so that figures from two machines can be told apart."""
    from hift.deploy.fuse import cpu_flags, cpu_model

    flags = cpu_flags()
    info = {"cpu": cpu_model(), "logical_cores": os.cpu_count(), "isa": [f for f in ISA_FLAGS if f in flags],
            "platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "numpy": np.__version__}
    for module in ("onnxruntime", "cv2"):
        try:
            info[module] = __import__(module).__version__
        except Exception:  # missing, or installed but broken (it is then no backend either)
            info[module] = None
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
    return info


def int8_support(isa: List[str]) -> str:
    """What the CPU offers int8 matrix products (what makes int8 worth having)."""
    from hift.deploy.quantize import INT8_DOT_PRODUCT_FLAGS

    fast = [flag for flag in INT8_DOT_PRODUCT_FLAGS if flag in isa]
    if fast:
        return "int8 dot-product instructions: " + ", ".join(fast)
    return "no VNNI/AMX on this CPU: int8 runs on 16-bit multiply-add kernels, little faster than fp32"


# ---------------------------------------------------------------------------------------------
# Runs


def time_tracker(tracker, frames: np.ndarray, init_box) -> Tuple[float, Dict[str, float], List]:
    """Init on frame 0, update on the rest (:func:`hift.tracking.run.run_tracker`): (fps over the
    updates, ms per update of each stage, boxes of the updates)."""
    from hift.tracking.timing import NO_TIMING, StageTimer

    timer = StageTimer()
    tracker.timer = tracker.backend.timer = timer
    try:
        run = _run_all(tracker, frames, init_box, on_first=timer.reset)
    finally:
        tracker.timer = tracker.backend.timer = NO_TIMING
    updates = len(frames) - 1
    total = float(sum(run.seconds[1:]))
    seconds = dict(timer.seconds)
    stages = {name: 1e3 * seconds.get(name, 0.0) / updates for name in STAGES if name != "post"}
    network = 1e3 * seconds.get("network", 0.0) / updates
    if "backbone" not in seconds:  # a backend that runs as one call: split below (ONNX) or all head
        stages["head"] = network
    stages["post"] = max(0.0, 1e3 * total / updates - sum(stages.values()))
    return updates / total, stages, run.boxes[1:]


def time_peer(frames: np.ndarray, init_box, make_peer) -> float:
    """fps of a peer tracker (``make_peer()``: init/update) over the updates of the same sequence."""
    run = _run_all(make_peer(), frames, init_box)
    return (len(frames) - 1) / float(sum(run.seconds[1:]))


def _run_all(tracker, frames: np.ndarray, init_box, on_first: Callable[[], None] = lambda: None):
    """The run of ``tracker`` over every frame (``on_first`` called once the tracker is initialised);
    a frame that stops the run is an error here: the sequence is generated."""
    from hift.tracking.run import run_tracker

    def on_frame(index, frame, box):
        if index == 0:
            on_first()

    run = run_tracker(tracker, enumerate(frames), init_box, on_frame=on_frame)
    if run.error is not None:
        raise run.error
    return run


def spread(values: List[float]) -> Dict[str, float]:
    """Median, minimum and maximum of a list of figures."""
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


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


# ---------------------------------------------------------------------------------------------
# The whole benchmark


def load_bench_model(weights: Optional[str], backbone: Optional[str] = None):
    """(model, checkpoint data or None, description): --weights; else the shipped default model
    when its backbone is ``backbone`` (or none is named); else random weights of ``backbone``."""
    from hift.io.checkpoint import default_weights_path, model_from_checkpoint, read_checkpoint
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    if weights:
        data = read_checkpoint(weights)
        return model_from_checkpoint(data, weights, torch.device("cpu")), data, str(weights)
    default = default_weights_path()
    if default is not None:
        data = read_checkpoint(default)
        model = model_from_checkpoint(data, default, torch.device("cpu"))
        if backbone is None or model.config.backbone == backbone:
            return model, data, f"shipped default model ({default.name}, {model.config.backbone})"
        note = f"the shipped model is {model.config.backbone}"
    else:
        note = "this build ships no model"
    backbone = backbone or "alexnet"
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone=backbone)).eval()
    return model, None, f"random weights of the published architecture on {backbone} ({note})"


def _make_trackers(make_tracker: Callable, names, model, params, device) -> Tuple[dict, Dict[str, float]]:
    """({name: tracker}, {name: seconds to construct it}): start-up (graphs, compilation), apart
    from the timed runs; the first crop's tuning is added to it at the warm-up."""
    trackers, startup = {}, {}
    for name in names:
        start = time.perf_counter()
        trackers[name] = make_tracker(model, backend=name, device=str(device), params=params)
        startup[name] = time.perf_counter() - start
    return trackers, startup


def _onnx_split(backend, params, sequence, init_box, threads) -> float:
    """Backbone share of the ONNX search graph, profiled on the template and search crops of frames 0 and 1."""
    from hift.tracking.crop import context_size, crop_patch

    x, y, w, h = init_box
    center = (x + (w - 1) / 2, y + (h - 1) / 2)
    mean = np.mean(sequence[0], axis=(0, 1))
    side = context_size(w, h, params.context_amount)
    template = crop_patch(sequence[0], center, params.exemplar_size, round(side), mean)
    search = crop_patch(sequence[1], center, params.instance_size,
                        round(side * params.instance_size / params.exemplar_size), mean)
    features = backend.template_session.run(backend.feature_names,
                                            {backend.template_input: backend._input(template).copy()})
    feeds = {backend.search_input: backend._input(search).copy(), **dict(zip(backend.feature_names, features))}
    return onnx_backbone_share(backend.search_path, feeds, threads)


def run_bench(make_tracker: Callable, weights: Optional[str] = None, backend: str = "fused", device: str = "cpu",
              frames: int = 100, repeats: int = 3, backbone: Optional[str] = None,
              peer: Optional[Tuple[str, Callable]] = None, threads: Optional[int] = None,
              compare=None, published: bool = False, progress: bool = True, param=None) -> dict:
    """Run the benchmark; returns the result dict (the JSON schema plus details). ``compare``: a
    backend name or a list of them, each timed interleaved with ``backend``; ``peer``: a (label,
    maker) pair or a list of them, each timed interleaved too; ``param``: tracker parameters
    (name: value, as ``--param`` gives) over the model's or the published ones.

    ``make_tracker(model, backend=, device=, params=)`` builds each timed tracker
    (:func:`hift.build_tracker`, which sits above this layer, is what ``hift bench`` passes)."""
    from hift.tracking.device import resolve_device
    from hift.tracking.params import TrackerParams
    from hift.tracking.tracker import tracker_params_from_checkpoint

    threads = threads or torch.get_num_threads()
    torch_device = resolve_device(device)
    model, data, weights_description = load_bench_model(weights, backbone)
    model = model.to(torch_device).eval()
    params = TrackerParams() if published or data is None else tracker_params_from_checkpoint(data)
    params = params.with_overrides(param or {}, "--param")
    peers = [peer] if isinstance(peer, tuple) else list(peer or [])
    sequence, ground_truth, generator = bench_sequence(frames + 1)
    init_box = tuple(float(v) for v in ground_truth[0])
    gflop = count_gflop_per_frame(model)
    others = [compare] if isinstance(compare, str) else list(compare or [])
    names = [backend] + [name for name in dict.fromkeys(others) if name != backend]
    trackers, startup = _make_trackers(make_tracker, names, model, params, torch_device)
    shares = {name: _onnx_split(tracker.backend, params, sequence, init_box, threads)
              for name, tracker in trackers.items() if name in ("onnxruntime", "int8")}
    warm = sequence[:min(len(sequence), 4)]
    for name, tracker in trackers.items():  # first use: the fused backend measures its convolutions here
        time_tracker(tracker, warm, init_box)
        startup[name] += getattr(tracker.backend, "startup_seconds", 0.0)
    runs, peer_runs, peaks = _timed_runs(trackers, sequence, init_box, repeats, peers, progress,
                                         torch_device.type == "cpu")
    peak = statistics.median(peaks) if peaks else float("nan")
    entries = {name: {**_summary(name, runs[name], shares.get(name), gflop, peak, trackers[name].backend),
                      "runs_as": trackers[name].backend.name, "startup_s": startup[name]} for name in names}
    result = _result(entries[backend], params, gflop, peak, peaks, threads, frames, repeats, torch_device,
                     weights_description, f"{generator}, {sequence.shape[2]}x{sequence.shape[1]}, {frames} updates")
    compared = [{**entries[name], "ratio": result["fps"] / entries[name]["fps"]["median"]} for name in names[1:]]
    if compared:
        result["compare"], result["compared"] = compared[0], compared
    if peers:  # "peer": the first, as before several could be timed
        result["peers"] = [{"name": label, "fps": spread(fps), "fps_runs": fps,
                            "ratio": result["fps"] / statistics.median(fps)} for (label, _), fps in zip(peers, peer_runs)]
        result["peer"] = result["peers"][0]
    if param:  # the values as the tracker took them
        result["param"] = {name: getattr(params, name) for name in param}
    return result


def _timed_runs(trackers: Dict[str, object], sequence: np.ndarray, init_box, repeats: int,
                peers: List[Tuple[str, Callable]], progress: bool, gemm_peaks: bool):
    """(runs per backend name, fps per repeat of each peer, GEMM peaks), the backends and peers
    interleaved run by run so that the load on the machine falls on every one alike."""
    from tqdm import tqdm

    runs: Dict[str, list] = {name: [] for name in trackers}
    peer_runs: List[List[float]] = [[] for _ in peers]
    peaks: List[float] = []
    bar = tqdm(total=repeats * (len(trackers) + len(peers)), desc="hift bench", unit="run",
               disable=not progress, leave=False)
    for _ in range(repeats):
        if gemm_peaks:
            peaks.append(gemm_peak_gflops())
        for name, tracker in trackers.items():
            runs[name].append(time_tracker(tracker, sequence, init_box))
            bar.update()
        for (_, make_peer), fps in zip(peers, peer_runs):
            fps.append(time_peer(sequence, init_box, make_peer))
            bar.update()
    bar.close()
    return runs, peer_runs, peaks


def _summary(name: str, runs: list, share: Optional[float], gflop: float, peak: float, backend) -> dict:
    """One backend's figures over its runs; ``share``: the backbone's part of one ONNX call."""
    fps_runs = [fps for fps, _, _ in runs]
    stages = {stage: spread([run[1][stage] for run in runs]) for stage in STAGES}
    if share is not None:
        network = [run[1]["head"] for run in runs]
        stages["backbone"] = spread([share * v for v in network])
        stages["head"] = spread([(1 - share) * v for v in network])
    fps = spread(fps_runs)
    entry = {"backend": name, "fps": fps, "fps_runs": fps_runs, "stages_ms": stages,
             "nominal_gflops": gflop * fps["median"], "roofline_ratio": gflop * fps["median"] / peak}
    algorithms = getattr(backend, "conv_algorithms", None)
    if algorithms:
        entry["conv_algorithms"] = [{k: v for k, v in e.items() if k != "measured"} for e in algorithms]
    return entry


def _result(main: dict, params, gflop: float, peak: float, peaks: List[float], threads: int, frames: int,
            repeats: int, device, weights_description: str, sequence_description: str) -> dict:
    """The result dict of the main backend's summary ``main``."""
    from hift.tracking.params import TrackerParams

    machine = machine_info()
    result = {
        "backend": main["backend"], "runs_as": main["runs_as"], "startup_s": main["startup_s"], "threads": threads, "fps": main["fps"]["median"], "fps_spread": main["fps"],
        "fps_runs": main["fps_runs"],
        "stages_ms": {stage: value["median"] for stage, value in main["stages_ms"].items()},
        "stages_ms_spread": main["stages_ms"], "gflop_per_frame": gflop, "nominal_gflops": main["nominal_gflops"],
        "peak_gflops": peak, "peak_gflops_runs": peaks, "roofline_ratio": main["roofline_ratio"],
        "tracker_params": "published" if params == TrackerParams() else params.__dict__.copy(),
        "frames": frames, "repeats": repeats, "device": str(device), "weights": weights_description,
        "sequence": sequence_description, "machine": machine,
    }
    if "conv_algorithms" in main:
        result["conv_algorithms"] = main["conv_algorithms"]
    if main["backend"] == "int8":
        result["int8_support"] = int8_support(machine["isa"])
    return result


def _fps_text(fps: Dict[str, float]) -> str:
    return f"{fps['median']:.1f} FPS median (min {fps['min']:.1f}, max {fps['max']:.1f})"


def format_report(result: dict) -> str:
    stages = result["stages_ms"]
    params = result["tracker_params"]
    timed = ("the published tracker" if params == "published" else
             "the model's tracker parameters (" + ", ".join(
                 f"{k}={params[k]}" for k in ("online_filter", "template_update", "scale_filter") if params.get(k)) + ")")
    if result.get("param"):
        timed += " with --param " + ",".join(f"{k}={v}" for k, v in result["param"].items())
    machine = result["machine"]
    lines = [
        f"hift bench: backend {result['backend']}"
        + (f" ({result['runs_as']})" if result['runs_as'] != result['backend'] else "")
        + f", {result['threads']} threads, {result['device']}; "
        f"weights: {result['weights']}",
        f"  machine: {machine['cpu']}, {machine['logical_cores']} logical cores, {' '.join(machine['isa']) or 'no listed ISA flags'}; "
        f"torch {machine['torch']}, onnxruntime {machine['onnxruntime']}",
        f"  timed: {timed}; {result['sequence']}; medians of {result['repeats']} runs",
        "  stage latency (ms/frame): " + ", ".join(f"{name} {stages[name]:.2f}" for name in STAGES if stages[name] >= 0.005)
        + f"  (sum {sum(stages.values()):.1f})",
        f"  {result['gflop_per_frame']:.2f} GFLOP per frame (direct-convolution count): {result['nominal_gflops']:.1f} "
        f"nominal GFLOP/s = {result['roofline_ratio']:.2f} x the {result['peak_gflops']:.1f} GFLOP/s fp32 GEMM peak "
        f"measured now (FFT/Winograd convolutions do fewer operations, so this can pass 1)",
    ]
    if "conv_algorithms" in result:
        counts: Dict[str, int] = {}
        for entry in result["conv_algorithms"]:
            counts[entry["algorithm"]] = counts.get(entry["algorithm"], 0) + 1
        lines.append("  convolution algorithms (measured on this CPU at first use, cached): "
                     + ", ".join(f"{count} {name}" for name, count in sorted(counts.items())))
    if "int8_support" in result:
        lines.append(f"  int8: {result['int8_support']}")
    for other in result.get("compared", []):
        lines.append(f"  {other['backend']}: {_fps_text(other['fps'])}; {result['backend']} / {other['backend']} = "
                     f"{other['ratio']:.2f} (medians, same run); start-up {other['startup_s']:.2f} s")
    for peer in result.get("peers", []):
        lines.append(f"  peer {peer['name']}: {_fps_text(peer['fps'])}; {result['backend']} / peer = {peer['ratio']:.2f}")
    lines.append(f"  start-up (construction and first-crop tuning, not in the FPS): {result['startup_s']:.2f} s")
    lines.append(f"hift bench: {_fps_text(result['fps_spread'])} end to end over {result['repeats']} runs")
    return "\n".join(lines)


def write_json(path, result: dict) -> None:
    import json

    from hift.io.atomic import write_text_atomic

    write_text_atomic(path, json.dumps(result, indent=2) + "\n")
