"""hift: the Hierarchical Feature Transformer tracker (Cao et al., ICCV 2021).

Layers, each importing only the ones above it in this list:
``errors``/``config`` (plain helpers), ``models`` (networks, no I/O), ``io`` (files: checkpoints,
frames, ground truth, atomic writes), ``tracking`` (crop, tracker, eager backend, peers), ``deploy``
(fused/ONNX/int8 backends), ``factory`` (builds trackers), ``data`` (datasets, pairs, labels),
``training``, ``evaluation``, ``cli``.

Entry points: ``hift.build_tracker(weights, backend=, device=, params=)`` (the one way to build a
tracker; ``hift.build_peer(name)`` for the others), ``hift.HiFTTracker`` (``init(frame, box)``,
``update(frame)``; ``HiFTTracker.from_checkpoint()`` for the shipped model), ``hift.load_model(path)``
and ``hift.TrackerParams``. They are imported on first use, so that ``import hift`` (and the CLI's
start-up, which answers ``--help`` and bad input without torch) stays light.
"""

__version__ = "0.1.0"

# name -> module that defines it; resolved by __getattr__ (PEP 562) on first access
_ENTRY_POINTS = {
    "HiFTTracker": "hift.tracking.tracker",
    "TrackerParams": "hift.tracking.params",
    "load_model": "hift.io.checkpoint",
    "build_tracker": "hift.factory",
    "build_peer": "hift.factory",
}
__all__ = ["__version__", *_ENTRY_POINTS]


def __getattr__(name):
    module = _ENTRY_POINTS.get(name)
    if module is None:
        raise AttributeError(f"module 'hift' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_ENTRY_POINTS))
