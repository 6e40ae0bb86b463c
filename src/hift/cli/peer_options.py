"""The peer trackers' options, one set for ``hift test`` and ``hift bench``."""

from __future__ import annotations

from hift.tracking.peers import (NANO3_BACKENDS, NANO3_ENV, NANO3_WEIGHTS, NANO_BACKBONE, NANO_ENV, NANO_NECKHEAD,
                                 PEER_NAMES, TRACKERS, VIT_ENV, VIT_NET, PeerFiles)


def tracker_lines(names=None) -> str:
    """``name: what it is`` for each tracker, for a help text."""
    return "; ".join(f"{name}: {TRACKERS[name]}" for name in (names or TRACKERS))


def add_peer_arguments(parser) -> None:
    """``--nano-dir/--nano-backbone/--nano-head``, ``--nano3-dir/--nano3-backend`` and ``--vit-dir``."""
    group = parser.add_argument_group(
        "peer model files", "default for each: its environment variable")
    group.add_argument("--nano-dir", metavar="DIR", help=f"nano: folder with {NANO_BACKBONE} and {NANO_NECKHEAD} "
                       f"(${NANO_ENV}; nanotrack_v2/)")
    group.add_argument("--nano-backbone", metavar="ONNX", help="nano: the backbone ONNX file (default: in --nano-dir)")
    group.add_argument("--nano-head", metavar="ONNX", help="nano: the neck/head ONNX file (default: in --nano-dir)")
    group.add_argument("--nano3-dir", metavar="DIR", help=f"nano3: folder with {NANO3_WEIGHTS} (and, for the "
                       f"onnxruntime backend, the authors' two ONNX files), or the weights file (${NANO3_ENV}; "
                       "nanotrack_v3/)")
    group.add_argument("--nano3-backend", choices=NANO3_BACKENDS, default="torch",
                       help="nano3: run the network in PyTorch (default) or the search crop in onnxruntime")
    group.add_argument("--vit-dir", metavar="DIR", help=f"vit: folder with {VIT_NET}, or the file (${VIT_ENV}; vittrack/)")


def peer_files(args) -> PeerFiles:
    return PeerFiles(nano_dir=args.nano_dir, nano_backbone=args.nano_backbone, nano_head=args.nano_head,
                     nano3_dir=args.nano3_dir, nano3_backend=args.nano3_backend, vit_dir=args.vit_dir)


__all__ = ["PEER_NAMES", "TRACKERS", "add_peer_arguments", "peer_files", "tracker_lines"]
