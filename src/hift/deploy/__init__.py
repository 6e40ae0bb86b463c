"""Deployment: fused exact inference, ONNX export, onnxruntime and int8 backends."""

import os
import sys


def prefer_passive_threads() -> bool:
    """Make OpenMP worker threads sleep instead of spinning between parallel regions.

    The fused backend alternates between NNPACK (its own thread pool) and oneDNN/ATen (OpenMP).
    With libgomp's default spin-waiting, the idle pool's threads keep both cores busy while the
    other pool works, which more than doubles the median latency on a 2-core machine (measured:
    see the deploy notes). libgomp reads ``OMP_WAIT_POLICY`` when torch is first imported, so this
    works only before that; returns whether the setting is (now) in effect. A value the user set
    is kept.
    """
    if "OMP_WAIT_POLICY" in os.environ:
        return os.environ["OMP_WAIT_POLICY"].upper() == "PASSIVE"
    if "torch" in sys.modules:
        return False
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return True
