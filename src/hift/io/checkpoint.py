"""Reading and writing checkpoints.

Accepted inputs, all loaded strictly (every name and shape must match):
- released HiFT files: ``{'epoch': ..., 'state_dict': {...}}`` with ``backbone.*``/``grader.*`` keys,
  a bare state dict, and either with a ``module.`` prefix on every key (DataParallel);
- files hift writes: ``{'format': 'hift-checkpoint', 'architecture': 'hift', 'model_config': {...},
  'state_dict': {...}, ...}``, which carry their architecture so that loading needs no flags.
Half-precision weights (``hift export --format checkpoint --half``, which keeps BatchNorm statistics
and any tensor out of float16's range in float32) are cast to float32 on load.

Every file is verified before it is used: a zip checkpoint (PyTorch's format since 1.6) has each
member's CRC checked, and the files hift writes carry a SHA-256 digest of their tensors
(``tensors_sha256``: names, dtypes, shapes and bytes, in name order), checked on load. A damaged
file is a one-line CheckpointError (exit 2), never a model with different weights.
"""

from __future__ import annotations

import hashlib
import pickle
import re
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import torch

from hift.config import from_dict, to_dict
from hift.errors import CheckpointError, ConfigError, HiftError
from hift.io.atomic import atomic_path
from hift.models.config import ModelConfig
from hift.models.hift import HiFT, build_model
from hift.models.layout import is_released_layout, released_name, released_to_ours, strip_module_prefix

FORMAT = "hift-checkpoint"
ARCHITECTURES = ("hift",)
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
# The models shipped inside the package, by name (MODEL.md): the default (HiFT on NanoTrack v3's
# trunk, distilled from NanoTrack v3) and the EfficientNet-Lite0 model with the online filter.
SHIPPED_WEIGHTS = {"default": "hift_default.pt", "lite0": "hift_lite0.pt"}
DEFAULT_WEIGHTS = WEIGHTS_DIR / SHIPPED_WEIGHTS["default"]


def shipped_weights_path(name: str = "default") -> Optional[Path]:
    """The shipped model ``name`` (:data:`SHIPPED_WEIGHTS`), or None when this build lacks it."""
    path = WEIGHTS_DIR / SHIPPED_WEIGHTS[name]
    return path if path.is_file() else None


def default_weights_path() -> Optional[Path]:
    """The default model shipped inside the package, or None when this build ships none."""
    return shipped_weights_path("default")


def read_checkpoint(path: Union[str, Path]) -> Dict[str, Any]:
    """Load a checkpoint file into a dict (on the CPU); every failure is a one-line CheckpointError."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: is not a file")
    kind = _other_file_kind(path)
    if kind:
        raise CheckpointError(f"{path}: {kind}, not a PyTorch checkpoint")
    verify_zip(path)
    with warnings.catch_warnings(record=True) as caught:  # PyTorch's warnings go into hift's one line
        warnings.simplefilter("always")
        data = _load(path, caught)
    if not isinstance(data, Mapping):
        raise CheckpointError(f"{path}: not a checkpoint (holds a {type(data).__name__}, not a dict)")
    verify_digest(data, path)
    return dict(data)


def one_line(text: str) -> str:
    """``text`` on one line (whitespace runs, newlines included, become one space), uncut."""
    return re.sub(r"\s+", " ", str(text)).strip()


def _unpickler_reason(error: Exception) -> str:
    """What PyTorch's safe unpickler objected to, without its paragraph of advice."""
    text = str(error)
    match = re.search(r"WeightsUnpickler error:(.*?)(?:Check the documentation|$)", text, re.S)
    return one_line(match.group(1) if match else text) or type(error).__name__


def _warned(caught) -> str:
    """The first sentence of the first warning PyTorch gave while loading, as a clause (or '')."""
    for item in caught:
        sentence = one_line(str(item.message)).split(". ")[0].split(", which")[0].rstrip(".")
        if sentence:
            return f"; PyTorch: {sentence}"
    return ""


# How a file torch.save wrote begins: a zip's local header, or (the legacy format) the pickled magic number
_TORCH_FILE_STARTS = (b"PK\x03\x04", pickle.dumps(0x1950A86A20F9469CFC6C, protocol=2))


def _starts_as_torch_file(path: Path) -> bool:
    """``path`` begins as a file torch.save wrote (so a failure to read it is damage, not another format)."""
    try:
        with open(path, "rb") as stream:
            start = stream.read(max(len(prefix) for prefix in _TORCH_FILE_STARTS))
    except OSError:
        return False
    return start.startswith(_TORCH_FILE_STARTS)


def _other_file_kind(path: Path) -> str:
    """What ``path`` is when its first bytes say it is not a checkpoint ('' when they do not):
    empty, an ONNX model, or text."""
    try:
        with open(path, "rb") as stream:
            start = stream.read(4096)
    except OSError:
        return ""
    if not start:
        return "is empty (0 bytes)"
    if start.startswith(_TORCH_FILE_STARTS):
        return ""
    # an ONNX model is a protobuf ModelProto: field 1 (ir_version, a small varint) first, then one of its
    # fields 2-8 (producer, versions, domain, doc string, graph, opsets)
    if len(start) > 2 and start[0] == 0x08 and 1 <= start[1] <= 30 and start[2] in b"\x12\x1a\x22\x28\x32\x3a\x42":
        return "is an ONNX model (hift's exports are folders: give the export's folder to --weights)"
    if b"\x00" not in start:
        try:
            start.decode("utf-8")
            return "is a text file"
        except UnicodeDecodeError:
            pass
    return ""


def _load(path: Path, caught) -> Any:
    """``torch.load`` with tensors and plain data only; each failure one CheckpointError line:
    a file that begins as torch.save's and fails to read is damaged (truncated or corrupt); any
    other file that fails is not a PyTorch checkpoint, whichever error its bytes happened to raise."""
    try:
        return torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        if "GLOBAL" in str(error):  # torch's allow-list stopped a global (a class, a function) of the pickle
            raise CheckpointError(f"{path}: holds Python objects besides tensors and plain data (a pickle that "
                                  "could run code when loaded); refused, nothing in it was run") from None
        raise CheckpointError(f"{path}: not a PyTorch checkpoint (the pickle does not read: "
                              f"{_unpickler_reason(error)}{_warned(caught)})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as error:
        # PyTorch's messages add paragraphs of advice: the first sentence says what failed
        reason = one_line(error).split(". ")[0][:200] or type(error).__name__
        if isinstance(error, OSError) or _starts_as_torch_file(path):
            raise CheckpointError(f"{path}: not a readable PyTorch checkpoint (truncated or corrupt? {reason})") from None
        raise CheckpointError(f"{path}: not a PyTorch checkpoint ({type(error).__name__}: {reason})") from None
    except Exception as error:  # unpickling errors come in many types
        reason = one_line(error)
        raise CheckpointError(f"{path}: not a PyTorch checkpoint ({type(error).__name__}"
                              f"{': ' + reason if reason else ''})") from None


def verify_zip(path: Path) -> None:
    """CheckpointError when ``path`` is a zip checkpoint one of whose members fails its CRC check
    (a flipped byte, a truncated copy); a file that is not a zip is left to the loader."""
    try:
        if not zipfile.is_zipfile(path):
            return
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, NotImplementedError) as error:
        raise CheckpointError(f"{path}: corrupt checkpoint (the zip does not read: {one_line(error)})") from None
    except OSError as error:
        raise CheckpointError(f"{path}: cannot read ({error.strerror or one_line(error)})") from None
    if bad is not None:
        bad = bad.split("/", 1)[-1]  # PyTorch roots the members at the name the file was written under
        raise CheckpointError(f"{path}: corrupt checkpoint (the CRC of {bad} does not match: the file is damaged "
                              "or was altered); refused")


def tensors_digest(state: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 hex digest of a state dict: each tensor's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def verify_digest(data: Mapping[str, Any], path: Union[str, Path] = "<checkpoint>") -> None:
    """CheckpointError when ``data`` carries ``tensors_sha256`` and its state dict does not match it."""
    stored = data.get("tensors_sha256")
    state = data.get("state_dict")
    if stored is None or not isinstance(state, Mapping):
        return
    if not all(isinstance(v, torch.Tensor) for v in state.values()) or tensors_digest(state) != stored:
        raise CheckpointError(f"{path}: corrupt checkpoint (its tensors do not match the digest stored with them: "
                              "the file is damaged or was altered); refused")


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


def _sealed(data: Dict[str, Any]) -> Dict[str, Any]:
    """``data`` with the digest of its state dict (``tensors_sha256``)."""
    return {**data, "tensors_sha256": tensors_digest(data["state_dict"])}


def write_checkpoint_file(path: Union[str, Path], data: Mapping[str, Any]) -> Path:
    """``torch.save`` of ``data`` to ``path`` atomically; a failed write (a full disk) is a
    HiftError naming the file and the cause, and leaves neither a temporary nor a partial file."""
    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            torch.save(data, str(tmp))
        except (RuntimeError, OSError) as error:
            raise HiftError(f"{path}: cannot write the checkpoint ({write_failure(error, tmp)})") from None
    return path


def _probe_error(target: Path) -> Optional[int]:
    """The errno a one-byte write to a special file ``target`` (a device such as /dev/full) gives, if any."""
    import os
    import stat

    try:
        if stat.S_ISREG(os.stat(target).st_mode):
            return None
        descriptor = os.open(target, os.O_WRONLY)
    except OSError:
        return None
    try:
        os.write(descriptor, b"\0")
    except OSError as error:
        return error.errno
    finally:
        os.close(descriptor)
    return None


def write_failure(error: BaseException, target: Union[str, Path]) -> str:
    """The cause of a failed write to ``target``, in words: a full disk or quota when the error, a
    probe of the device, or the free space of the folder says so (PyTorch's writer reports a full
    disk as an 'enforce fail ... unexpected pos'), else the error's own words."""
    import errno
    import shutil

    text = str(error)
    code = getattr(error, "errno", None) or _probe_error(Path(target))
    if code == errno.ENOSPC or "No space left" in text:
        return "no space left on the device"
    if code == errno.EDQUOT or "quota" in text.lower():
        return "disk quota exceeded"
    try:
        if shutil.disk_usage(Path(target).parent).free < 1 << 20:
            return "no space left on the device"
    except OSError:
        pass
    return getattr(error, "strerror", None) or one_line(error) or type(error).__name__


def save_checkpoint(path: Union[str, Path], model: HiFT, **extra: Any) -> Path:
    """Write a self-describing checkpoint, with the digest of its tensors, atomically (temporary
    file, then rename)."""
    return write_checkpoint_file(path, _sealed(checkpoint_dict(model, **extra)))


def save_inference_copy(source: Union[str, Path], destination: Union[str, Path], half: bool = True,
                        tracker_params: Optional[Mapping[str, Any]] = None,
                        data: Optional[Mapping[str, Any]] = None) -> Path:
    """Copy of a checkpoint with only what tracking needs (format, architecture, model config,
    weights, and the tracker parameters: ``tracker_params`` if given, else the source's, if any),
    floating-point weights stored as float16 when ``half`` (:func:`half_precision_state`; cast
    back to float32 on load); optimizer, scheduler and RNG state are dropped. Written atomically.
    ``data``: the source already read with :func:`read_checkpoint` (not read again)."""
    data = read_checkpoint(source) if data is None else data
    state, config, _ = split_checkpoint(data, source)
    model = build_model(ModelConfig(**{**to_dict(config), "backbone_pretrained": False}))
    load_state_strict(model, state, source)
    stored = half_precision_state(model) if half else model.state_dict()
    extra = {key: data[key] for key in ("epoch", "step", "validation_auc", "tracker_params") if key in data}
    if tracker_params is not None:
        extra["tracker_params"] = dict(tracker_params)
    return write_checkpoint_file(destination, _sealed({**checkpoint_dict(model, **extra), "state_dict": stored}))


def half_precision_state(model: torch.nn.Module) -> Dict[str, torch.Tensor]:
    """``model``'s state dict for a float16 file: floating-point tensors as float16, except
    BatchNorm's running statistics and any tensor float16 cannot hold (values beyond its 65504
    would become inf), which stay float32. A trained network's running variances reach millions."""
    from torch.nn.modules.batchnorm import _BatchNorm

    statistics = {f"{name}.{buffer}" if name else buffer for name, module in model.named_modules()
                  if isinstance(module, _BatchNorm) for buffer in ("running_mean", "running_var")}
    stored = {}
    for key, value in model.state_dict().items():
        if value.is_floating_point() and key not in statistics:
            half = value.half()
            value = half if bool(torch.isfinite(half).all()) else value
        stored[key] = value
    return stored
