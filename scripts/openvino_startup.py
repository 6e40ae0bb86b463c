"""How long the openvino backend takes to start from an exported folder: its ONNX graphs against
their OpenVINO IR (``hift export --format openvino DIR`` writes both), with no blob cache, a cold
one (empty: compile and write the blob) and a warm one (the blob of an earlier run), each in a
fresh process so that nothing of an earlier compile stays in memory.

    python scripts/openvino_startup.py DIR [DIR ...] [--threads 2] [--repeats 3] [--json out.json]

The six ways are interleaved within each repeat, so that a shared machine's load falls on all of
them alike; the report gives medians (seconds from the backend's construction to its compiled
graphs) and the ratios ONNX / IR, which are the figures to compare (only ratios of one run).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

# Run in the child: compile the folder's graphs (the ONNX files, or the IR the manifest names) and
# print the seconds the construction took, then one template and search step as a check.
CHILD = r"""
import json, sys, time
from pathlib import Path
import numpy as np
from hift.deploy.onnx_export import MANIFEST
from hift.deploy.openvino import OpenVinoBackend, exported_graphs
folder, kind, cache, threads = Path(sys.argv[1]), sys.argv[2], sys.argv[3] == "1", int(sys.argv[4])
manifest = json.loads((folder / MANIFEST).read_text())
if kind == "onnx":
    manifest = {branch: {"file": manifest[branch]["file"]} for branch in ("template", "search")}
template, search = exported_graphs(folder, manifest)
start = time.perf_counter()
backend = OpenVinoBackend(template, search, threads, cache=cache)
seconds = time.perf_counter() - start
backend.set_template(backend.template(np.zeros((127, 127, 3), np.uint8)))
backend.predict(np.zeros((287, 287, 3), np.uint8))
cached = [bool(m.get_property("LOADED_FROM_CACHE")) for m in (backend.template_model, backend.search_model)]
print(json.dumps({"graph": template.suffix, "seconds": seconds, "from_cache": cached}))
"""

WAYS = [(kind, cache) for cache in ("none", "cold", "warm") for kind in ("onnx", "ir")]


def _child(folder: Path, kind: str, cache: str, cache_root: Path, threads: int, priming: bool = False) -> float:
    """Seconds one fresh process took to compile ``folder``'s graphs of ``kind`` with ``cache``
    (``priming``: the run that writes the warm cache's blobs)."""
    import os

    if cache == "cold":
        cache_root = Path(tempfile.mkdtemp(prefix="cold-", dir=cache_root))
    env = {**os.environ, "HIFT_CACHE_DIR": str(cache_root / kind if cache == "warm" else cache_root)}
    out = subprocess.run([sys.executable, "-c", CHILD, str(folder), kind, "0" if cache == "none" else "1",
                          str(threads)], env=env, capture_output=True, text=True, check=True)
    reply = json.loads(out.stdout.strip().splitlines()[-1])
    assert reply["graph"] == (".onnx" if kind == "onnx" else ".xml"), reply
    assert all(reply["from_cache"]) == (cache == "warm" and not priming), (folder, kind, cache, reply)
    return reply["seconds"]


def measure(folder: Path, threads: int, repeats: int) -> dict:
    """{way: [seconds per repeat]} for the six ways, interleaved; the warm caches primed first."""
    with tempfile.TemporaryDirectory(prefix="hift-ov-startup-") as root:
        for kind in ("onnx", "ir"):
            _child(folder, kind, "warm", Path(root), threads, priming=True)  # writes the blob the warm runs read
        runs = {f"{kind}/{cache}": [] for kind, cache in WAYS}
        for _ in range(repeats):
            for kind, cache in WAYS:
                runs[f"{kind}/{cache}"].append(_child(folder, kind, cache, Path(root), threads))
    return runs


def report(folder: Path, runs: dict) -> str:
    """Medians per way and the ONNX / IR ratio per cache state."""
    median = {way: statistics.median(seconds) for way, seconds in runs.items()}
    parts = [f"{cache} cache: ONNX {median[f'onnx/{cache}']:.2f} s, IR {median[f'ir/{cache}']:.2f} s, "
             f"ONNX / IR = {median[f'onnx/{cache}'] / median[f'ir/{cache}']:.2f}" for cache in ("none", "cold", "warm")]
    return f"{folder}: " + "; ".join(parts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="folders hift export --format openvino wrote")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results = {}
    for folder in args.folders:
        results[str(folder)] = measure(folder, args.threads, args.repeats)
        print(report(folder, results[str(folder)]), flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
