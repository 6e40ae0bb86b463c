"""hift: the Hierarchical Feature Transformer tracker (Cao et al., ICCV 2021).

Layers, each importing only the ones above it in this list:
``errors``/``config`` (plain helpers), ``models`` (networks, no I/O), ``io`` (files: checkpoints,
frames, atomic writes), ``tracking`` (crop, tracker, peers), ``data`` (datasets, pairs, labels),
``training``, ``evaluation``, ``deploy`` (fused/ONNX/int8 paths), ``cli``.
"""

__version__ = "0.1.0"
