"""Deployment: fused exact inference, ONNX export, onnxruntime and int8 backends."""

import os
import sys


def prefer_passive_threads() -> bool:
    """Make OpenMP worker threads sleep instead of spinning between parallel regions.

    For processes that share the cores with others (``hift train``'s data workers): libgomp's
    default spin-waiting keeps idle OpenMP threads busy, taking the time the other processes
    need. A process that runs alone is faster with the default: tracking is many short operations,
    and waking sleeping threads for each costs more than spinning (``hift bench`` of the published
    network on a 2-core Xeon: 12.3 and 11.7 FPS with PASSIVE against 17.2 and 14.7 with the
    default, alternating runs). libgomp reads ``OMP_WAIT_POLICY`` when torch is first imported,
    so this works only before that; returns whether the setting is (now) in effect. A value the
    user set is kept.
    """
    if "OMP_WAIT_POLICY" in os.environ:
        return os.environ["OMP_WAIT_POLICY"].upper() == "PASSIVE"
    if "torch" in sys.modules:
        return False
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return True
