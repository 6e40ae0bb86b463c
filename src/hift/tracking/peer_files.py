"""Where the peer trackers' model files are: options (:class:`PeerFiles`), else environment
variables; a missing file is an InputError naming the path, or the option and the variable.

- ``nano``: NanoTrack v2's two ONNX files for ``cv2.TrackerNano`` (``$HIFT_NANOTRACK_DIR``);
- ``nano3``: ``nanotrackv3_state_dict.pt`` (``$HIFT_NANOTRACK_V3_DIR``);
- ``vit``: ``vitTracker.onnx`` for ``cv2.TrackerVit`` (``$HIFT_VITTRACK_DIR``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple, Union

from hift.errors import InputError

PathLike = Union[None, str, Path]

NANO_BACKBONE = "nanotrack_backbone_sim.onnx"
NANO_NECKHEAD = "nanotrack_head_sim.onnx"
NANO_ENV = "HIFT_NANOTRACK_DIR"
NANO3_WEIGHTS = "nanotrackv3_state_dict.pt"  # = hift.models.backbones.mobilenetv3.WEIGHTS_FILE, without torch
NANO3_ENV = "HIFT_NANOTRACK_V3_DIR"
NANO3_BACKENDS = ("torch", "onnxruntime")
VIT_NET = "vitTracker.onnx"
VIT_ENV = "HIFT_VITTRACK_DIR"


@dataclass(frozen=True)
class PeerFiles:
    """Where the peers' model files are; None: the environment variable."""

    nano_dir: PathLike = None
    nano_backbone: PathLike = None
    nano_head: PathLike = None
    nano3_dir: PathLike = None  # folder of nanotrackv3_state_dict.pt, or the file itself
    nano3_backend: str = "torch"  # or onnxruntime
    vit_dir: PathLike = None  # folder of vitTracker.onnx, or the file itself


def default_nanotrack_dir() -> Optional[Path]:
    """``$HIFT_NANOTRACK_DIR`` if set, else None."""
    env = os.environ.get(NANO_ENV)
    return Path(env) if env else None


def nanotrack_paths(backbone: PathLike = None, neckhead: PathLike = None,
                    folder: PathLike = None) -> Tuple[Path, Path]:
    """Resolve NanoTrack v2's ONNX files; missing files are an InputError naming the path."""
    folder = Path(folder) if folder else default_nanotrack_dir()
    if backbone is None or neckhead is None:
        if folder is None:
            raise InputError(
                f"nano needs NanoTrack v2's ONNX files: give --nano-dir (or --nano-backbone and --nano-head), "
                f"or set ${NANO_ENV} to a folder with {NANO_BACKBONE} and {NANO_NECKHEAD}")
        backbone = backbone or folder / NANO_BACKBONE
        neckhead = neckhead or folder / NANO_NECKHEAD
    backbone, neckhead = Path(backbone), Path(neckhead)
    for path in (backbone, neckhead):
        if not path.is_file():
            raise InputError(f"nano: no ONNX file {path}")
    return backbone, neckhead


def model_file(given: PathLike, default: PathLike, file_name: str, peer: str, option: str, env: str,
               kind: str = "ONNX") -> Path:
    """A peer's model file: ``given`` (the file, or a folder holding ``file_name``), else ``default``;
    an InputError naming the path (or, with neither, the option and the variable) when absent."""
    path = given if given is not None else default
    if path is None:
        raise InputError(f"{peer} needs {file_name}: give {option}, or set ${env} to its folder")
    path = Path(path)
    if path.is_dir():
        path = path / file_name
    if not path.is_file():
        raise InputError(f"{peer}: no {kind} file {path}")
    return path


def vittrack_path(net: PathLike = None) -> Path:
    """Resolve VitTrack's ``vitTracker.onnx`` (a file, or a folder holding it)."""
    env = os.environ.get(VIT_ENV)
    return model_file(net, Path(env) if env else None, VIT_NET, "vit", "--vit-dir", VIT_ENV)
