"""Reading and writing checkpoints.

Accepted inputs, all loaded strictly (every name and shape must match):
- released HiFT files: ``{'epoch': ..., 'state_dict': {...}}`` with ``backbone.*``/``grader.*`` keys,
  a bare state dict, and either with a ``module.`` prefix on every key (DataParallel);
- files hift writes: ``{'format': 'hift-checkpoint', 'architecture': 'hift', 'model_config': {...},
  'state_dict': {...}, ...}``, which carry their architecture so that loading needs no flags.
Half-precision weights (used to keep the shipped model small) are cast to float32 on load.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import torch

from hift.config import from_dict, to_dict
from hift.errors import CheckpointError, ConfigError
from hift.io.atomic import atomic_path
from hift.models.config import ModelConfig
from hift.models.hift import HiFT, build_model
from hift.models.layout import is_released_layout, released_name, released_to_ours, strip_module_prefix

FORMAT = "hift-checkpoint"
ARCHITECTURES = ("hift",)
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "hift_default.pt"


def default_weights_path() -> Optional[Path]:
    """The model shipped inside the package, or None when this build ships none."""
    return DEFAULT_WEIGHTS if DEFAULT_WEIGHTS.is_file() else None


def read_checkpoint(path: Union[str, Path]) -> Dict[str, Any]:
    """Load a checkpoint file into a dict (on the CPU); every failure is a one-line CheckpointError."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: is not a file")
    try:
        data = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        if "GLOBAL" in str(error):  # torch's allow-list stopped a global (a class, a function) of the pickle
            raise CheckpointError(f"{path}: holds Python objects besides tensors and plain data (a pickle that "
                                  "could run code when loaded); refused, nothing in it was run") from None
        raise CheckpointError(f"{path}: not a PyTorch checkpoint (the pickle does not read: "
                              f"{str(error).splitlines()[0][:80]})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint (truncated or corrupt? {first[:120]})") from None
    except Exception as error:  # unpickling errors come in many types
        raise CheckpointError(f"{path}: not a PyTorch checkpoint ({type(error).__name__})") from None
    if not isinstance(data, Mapping):
        raise CheckpointError(f"{path}: not a checkpoint (holds a {type(data).__name__}, not a dict)")
    return dict(data)


def stored_model_config(stored: Mapping[str, Any], where: str) -> Dict[str, Any]:
    """A model config as files written by earlier versions hold it (a checkpoint's, a run's
    config.yaml), in today's keys: it may name the architecture (the checkpoint's top-level key
    says it) and a ``head_channels`` value, which no version ever read (the heads always had
    d_model channels, whatever it said), so both are dropped."""
    stored = dict(stored)
    stored.pop("architecture", None)
    stored.pop("head_channels", None)
    return stored


def split_checkpoint(data: Mapping[str, Any], path: Union[str, Path] = "<checkpoint>") -> Tuple[Dict[str, torch.Tensor], ModelConfig, bool]:
    """(state dict in hift names, model config, whether the file was in the released layout)."""
    if data.get("format") == FORMAT:
        architecture = data.get("architecture")
        if architecture not in ARCHITECTURES:
            raise CheckpointError(f"{path}: architecture {architecture!r} is not one hift can load ({', '.join(ARCHITECTURES)})")
        stored = stored_model_config(data.get("model_config") or {}, f"{path}: model_config")
        try:
            config = from_dict(ModelConfig, stored, where=f"{path}: model_config")
        except ConfigError as error:
            raise CheckpointError(str(error)) from None
        state = data.get("state_dict")
        released = False
    else:
        state = data["state_dict"] if isinstance(data.get("state_dict"), Mapping) else data
        config = ModelConfig()  # released files are the published AlexNet HiFT
        released = True
    if not isinstance(state, Mapping) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: not a model checkpoint (no state dict of tensors)")
    state = strip_module_prefix(state)
    if released:
        if not is_released_layout(state):
            raise CheckpointError(f"{path}: not a HiFT checkpoint (no 'grader.*' keys; first key {next(iter(state))!r})")
        state = released_to_ours(state)
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
    for key, value in state.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad = int((~torch.isfinite(value)).sum())
            shown = released_name(key) if released else key
            raise CheckpointError(f"{path}: weight {shown!r} holds {bad} non-finite value(s) (NaN or inf); "
                                  "the checkpoint is damaged or from a diverged run")
    return state, config, released


def load_state_strict(model: torch.nn.Module, state: Mapping[str, torch.Tensor], path: Union[str, Path] = "<checkpoint>",
                      released: bool = False) -> None:
    """``load_state_dict`` with names and shapes checked first, reported in one line."""
    expected = model.state_dict()
    name = released_name if released else (lambda key: key)
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing key {name(missing[0])!r}" + (f" (+{len(missing) - 1} more)" if len(missing) > 1 else ""))
        if unexpected:
            parts.append(f"unexpected key {name(unexpected[0])!r}" + (f" (+{len(unexpected) - 1} more)" if len(unexpected) > 1 else ""))
        raise CheckpointError(f"{path}: checkpoint does not fit the model: {'; '.join(parts)}")
    for key, value in expected.items():
        if tuple(state[key].shape) != tuple(value.shape):
            raise CheckpointError(
                f"{path}: checkpoint does not fit the model: {name(key)!r} has shape {tuple(state[key].shape)} "
                f"in the file, {tuple(value.shape)} in the model"
            )
    model.load_state_dict(state, strict=True)


def load_model(path: Union[str, Path], device: Union[str, torch.device] = "cpu") -> HiFT:
    """Build the network a checkpoint describes and load its weights strictly (eval mode)."""
    return model_from_checkpoint(read_checkpoint(path), path, device)


def model_from_checkpoint(data: Mapping[str, Any], path: Union[str, Path] = "<checkpoint>",
                          device: Union[str, torch.device] = "cpu") -> HiFT:
    """:func:`load_model` for a checkpoint already read with :func:`read_checkpoint`."""
    state, config, released = split_checkpoint(data, path)
    config.backbone_pretrained = False  # weights come from the file: no need for the ImageNet extra
    model = build_model(config)
    load_state_strict(model, state, path, released)
    return model.to(device).eval()


def state_digest(module: torch.nn.Module, salt: str = "") -> str:
    """SHA-1 hex digest of ``salt`` and ``module``'s state dict (names and bytes, in name order):
    equal for equal weights, whatever device or dtype view they came from."""
    import hashlib

    digest = hashlib.sha1(salt.encode())
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def checkpoint_dict(model: HiFT, **extra: Any) -> Dict[str, Any]:
    """The dict hift saves: format tag, architecture, model config, state dict, and ``extra``."""
    return {"format": FORMAT, "architecture": ARCHITECTURES[0],
            "model_config": to_dict(model.config), "state_dict": model.state_dict(), **extra}


def save_checkpoint(path: Union[str, Path], model: HiFT, **extra: Any) -> Path:
    """Write a self-describing checkpoint atomically (temporary file, then rename)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(checkpoint_dict(model, **extra), str(tmp))
    return path


def save_inference_copy(source: Union[str, Path], destination: Union[str, Path], half: bool = True,
                        tracker_params: Optional[Mapping[str, Any]] = None,
                        data: Optional[Mapping[str, Any]] = None) -> Path:
    """Copy of a checkpoint with only what tracking needs (format, architecture, model config,
    weights, and the tracker parameters: ``tracker_params`` if given, else the source's, if any),
    floating-point weights stored as float16 when ``half`` (cast back to float32 on load);
    optimizer, scheduler and RNG state are dropped. Written atomically. ``data``: the source
    already read with :func:`read_checkpoint` (not read again)."""
    data = read_checkpoint(source) if data is None else data
    state, config, _ = split_checkpoint(data, source)
    model = build_model(ModelConfig(**{**to_dict(config), "backbone_pretrained": False}))
    load_state_strict(model, state, source)
    stored = {k: (v.half() if half and v.is_floating_point() else v) for k, v in model.state_dict().items()}
    extra = {key: data[key] for key in ("epoch", "step", "validation_auc", "tracker_params") if key in data}
    if tracker_params is not None:
        extra["tracker_params"] = dict(tracker_params)
    path = Path(destination)
    with atomic_path(path) as tmp:
        torch.save({**checkpoint_dict(model, **extra), "state_dict": stored}, str(tmp))
    return path
