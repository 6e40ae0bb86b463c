"""``hift doctor``: what this installation has, one line each: versions, the OpenCV build (GUI or
headless, and whose files ``cv2`` is), the live window, the backends and the extras."""

from __future__ import annotations

import base64
import hashlib
import importlib
import importlib.metadata as metadata
import importlib.util
import os
import re
import sys
from pathlib import Path
from typing import Dict, List, Optional, Tuple

DISTRIBUTION = "hift-tracker"
EXTRA_MARKER = re.compile(r"""extra\s*==\s*["']([A-Za-z0-9._-]+)["']""")
REQUIREMENT_NAME = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)")


def add_parser(subparsers):
    return subparsers.add_parser(
        "doctor", help="say what this installation has: OpenCV build, window, backends, extras",
        description="One line each: hift, Python, torch and numpy versions; the OpenCV build (GUI or headless) and "
                    "which installed distribution its files are; what draws --show; which backends import; "
                    "which extras of hift-tracker are installed. Exit 0 whatever is missing.")


def normalise(name: str) -> str:
    """A distribution name as pip compares them (PEP 503: case and runs of -_. do not matter)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def installed_version(name: str) -> Optional[str]:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def extras_of(requirements: List[str]) -> Dict[str, List[str]]:
    """{extra: [distribution names]} from a distribution's ``Requires-Dist`` lines (``''``: the core)."""
    extras: Dict[str, List[str]] = {}
    for line in requirements:
        name = REQUIREMENT_NAME.match(line)
        marker = EXTRA_MARKER.search(line.split(";", 1)[1]) if ";" in line else None
        if name:
            extras.setdefault(marker.group(1) if marker else "", []).append(name.group(1))
    return extras


def extra_lines() -> List[str]:
    """``extra NAME: installed (dist version, ...)`` or ``missing DIST`` for each extra of hift-tracker."""
    try:
        requirements = metadata.requires(DISTRIBUTION) or []
    except metadata.PackageNotFoundError:
        return [f"extras: unknown ({DISTRIBUTION} is not installed as a distribution; `pip install -e .` makes it one)"]
    lines = []
    for extra, names in sorted(extras_of(requirements).items()):
        found = {name: installed_version(name) for name in names}
        missing = [name for name, version in found.items() if version is None]
        what = "core requirements" if extra == "" else f"extra {extra}"
        state = f"missing {', '.join(missing)}" if missing else "installed"
        lines.append(f"{what}: {state} ({', '.join(f'{n} {v}' for n, v in found.items() if v)})"
                     if len(missing) < len(names) else f"{what}: {state}")
    return lines


def _record_hash(path: Path) -> str:
    """A file's sha256 as RECORD writes it (urlsafe base64, no padding)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return base64.urlsafe_b64encode(digest.digest()).rstrip(b"=").decode()


def module_owners(module: str) -> List[Tuple[str, str, bool]]:
    """(distribution, version, whether the module's files on disk are the ones it installed) for
    every installed distribution that installs top-level ``module``; compared by the RECORD hash
    of its largest file (the compiled extension, where there is one)."""
    owners = []
    for dist in metadata.distributions():
        files = [f for f in (dist.files or []) if f.parts and f.parts[0] == module and f.hash is not None]
        if not files:
            continue
        largest = max(files, key=lambda f: f.size or 0)
        on_disk = Path(dist.locate_file(largest))
        matches = on_disk.is_file() and _record_hash(on_disk) == largest.hash.value
        owners.append((dist.metadata["Name"], dist.version, matches))
    return owners


def opencv_line() -> str:
    """``opencv V: GUI (QT5)`` or ``headless``, and which distribution's files ``cv2`` is."""
    try:
        import cv2
    except ImportError as error:
        return f"opencv: not importable ({error})"
    gui = "NONE"
    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("GUI:"):
            gui = line.split(":", 1)[1].strip() or "NONE"
    build = "headless (no GUI)" if gui.upper() == "NONE" else f"GUI ({gui})"
    owners = module_owners("cv2")
    active = [f"{name} {version}" for name, version, matches in owners if matches]
    text = f"opencv {cv2.__version__}: {build}; files of {', '.join(active) or 'no installed distribution'}"
    if len(owners) > 1:
        text += (f"; {len(owners)} distributions install cv2 ({', '.join(name for name, _, _ in owners)}): "
                 "reinstalling or removing one replaces or deletes the other's files")
    return text


def window_line() -> str:
    """What draws ``--show`` here and whether a display is set."""
    from hift.io.display import has_display_for, pygame_display_answers, window_system

    system = window_system()
    if system is None:
        return 'window for --show: none (pip install "hift-tracker[gui]" installs pygame)'
    version = installed_version("pygame") if system == "pygame" else "OpenCV's GUI"
    display = os.environ.get("WAYLAND_DISPLAY") or os.environ.get("DISPLAY") or os.environ.get("SDL_VIDEODRIVER")
    where = f"display {display}" if display else ("the desktop" if has_display_for(system) else "no display set")
    if system == "pygame" and has_display_for(system) and pygame_display_answers() is None:
        where += ", which does not answer: --show cannot open a window"
    return f"window for --show: {system} {version or ''} ({where})".replace("  ", " ")


def importable(module: str) -> Tuple[bool, str]:
    """(whether ``module`` imports, why not in a few words)."""
    if importlib.util.find_spec(module.split(".")[0]) is None:
        return False, "not installed"
    try:
        importlib.import_module(module)
    except Exception as error:  # a broken install: say so, do not fail the doctor
        return False, f"{type(error).__name__}: {str(error).strip().splitlines()[0] if str(error).strip() else ''}"
    return True, ""


def backend_lines() -> List[str]:
    """One line per backend: importable, or why not and which extra installs it."""
    checks = [("fused", "hift.deploy.fuse", "torch", ""), ("eager", "torch", "torch", ""),
              ("onnxruntime", "onnxruntime", "onnxruntime", "the onnx extra"),
              ("int8", "onnxruntime.quantization", "onnxruntime", "the onnx extra"),
              ("openvino", "openvino", "openvino", "the openvino extra"),
              ("tensorrt", "tensorrt", "tensorrt", "the tensorrt extra and a CUDA GPU")]
    lines = []
    for name, module, distribution, note in checks:
        ok, why = importable(module)
        version = installed_version(distribution) if ok else None
        state = f"yes ({distribution} {version})" if ok else f"no ({why})"
        lines.append(f"backend {name}: {state}" + (f"; {note}" if note and not ok else ""))
    return lines


def version_lines() -> List[str]:
    import hift

    torch_version = installed_version("torch")
    cuda = ""
    if torch_version:
        import torch

        cuda = f", CUDA {torch.version.cuda} ({torch.cuda.device_count()} devices)" if torch.cuda.is_available() \
            else ", CUDA: none"
    return [f"hift {hift.__version__} ({Path(hift.__file__).parent})",
            f"python {sys.version.split()[0]} ({sys.executable})",
            f"torch {torch_version or 'not installed'}{cuda}; numpy {installed_version('numpy') or 'not installed'}"]


def doctor_lines() -> List[str]:
    return version_lines() + [opencv_line(), window_line()] + backend_lines() + extra_lines()


def run(args) -> int:
    print("\n".join(doctor_lines()))
    return 0
