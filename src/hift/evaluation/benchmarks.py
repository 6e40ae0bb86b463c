"""Benchmark readers behind one interface: a :class:`Benchmark` is a list of :class:`Sequence`.

A sequence has a name, its frame paths, the ground truth as an (N, 4) float array of
``x, y, w, h`` (NaN where the target is absent or not annotated), its attributes, and for LaSOT
and GOT-10k a per-frame ``absent`` flag from the benchmark's own files.

Layouts (ROOT is ``--root``; every reader also accepts an annotation-only folder, enough for
``hift eval``, which needs no frames):

=============  ==========================================================================
UAV123         official ``ROOT/data_seq/UAV123/<folder>/%06d.jpg`` + ``ROOT/anno/UAV123/<seq>.txt``
               (51 sequences are frame ranges of a shared folder: table ``UAV123_frames.json``);
               HiFT's flattened ``ROOT/data_seq/<seq>/`` + ``ROOT/anno/<seq>.txt``;
               annotations only ``ROOT/<seq>.txt``
UAV123_10fps   the same with ``UAV123_10fps`` and its own frame ranges
UAV20L         ``ROOT/anno/UAV20L/<seq>.txt``, frames from ``ROOT/data_seq/UAV123/<folder>``
DTB70          ``ROOT/<Seq>/img/*.jpg`` + ``ROOT/<Seq>/groundtruth_rect.txt``; or ``ROOT/<Seq>.txt``
UAVDT          ``ROOT/data_seq/<seq>/`` (or ``UAV-benchmark-S/<seq>/``) + ``ROOT/anno/<seq>_gt.txt``
               (or ``<seq>.txt``); or ``ROOT/<seq>.txt``
VisDrone       ``ROOT/sequences/<seq>/`` + ``ROOT/annotations/<seq>.txt``; or ``ROOT/<seq>.txt``
OTB100         ``ROOT/<Seq>/img/*.jpg`` + ``groundtruth_rect.txt`` (``groundtruth_rect.K.txt`` gives
               ``<Seq>-K``, as pysot names them); frame ranges of David, Football1, Freeman3,
               Freeman4, Diving from ``OTB100_frames.json``
GOT10k_val     ``ROOT/[val/]GOT-10k_Val_xxxxxx/*.jpg`` + ``groundtruth.txt`` + ``absence.label``
LaSOT          ``ROOT/[<class>/]<class>-<n>/img/*.jpg`` + ``groundtruth.txt`` + ``full_occlusion.txt``
               + ``out_of_view.txt``; ``ROOT/testing_set.txt`` (official) selects the test split
folder         ``ROOT/<seq>/img/*`` (or images in ``ROOT/<seq>/``) + ``groundtruth.txt`` or
               ``groundtruth_rect.txt``
=============  ==========================================================================

Attributes ship as tables for UAV123 / UAV123_10fps (12, from pytracking's specification; the
counts match the UAV123 paper) and DTB70 (11 flags from the authors' ``anno/att``; the authors'
code names the first ten, the 11th is taken as MB, motion blur, per the DTB70 paper). UAV20L,
UAVDT, VisDrone, OTB100, GOT-10k and LaSOT are read without attributes.

When no layout matches, the error says what was expected where. A root holding only some
sequences of a benchmark works: select them with ``sequences`` (``--sequences``), otherwise a
warning says that the scores are not comparable with the full benchmark.

Names: for the benchmarks with a fixed list (UAV123, UAV123_10fps, UAV20L, DTB70) a file or
folder is matched to the list without regard to case and the sequence takes the benchmark's
spelling (``gull2/`` is DTB70's ``Gull2``); one that is no sequence of the benchmark is left out
with a warning naming it (never scored into the mean), and two for one sequence are an
InputError. ``--sequences`` names are matched the same way, a name given twice counts once, and
an unknown one is an InputError suggesting the nearest names. Frames are listed as every hift
command lists them (:func:`hift.io.frames.list_frames`): hidden files (macOS ``._00001.jpg``)
skipped, numbers in names in numeric order (``2.jpg`` before ``10.jpg``).
"""

from __future__ import annotations

import difflib
import json
import warnings
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Sequence as Seq, Tuple, Union

import numpy as np

from hift.errors import InputError
from hift.evaluation.results import ResultWarning, read_boxes, some_names
from hift.io.frames import is_frame_file, list_frames

TABLES = Path(__file__).parent / "tables"

DATASETS = ("UAV123", "UAV123_10fps", "UAV20L", "DTB70", "UAVDT", "VisDrone", "OTB100",
            "GOT10k_val", "LaSOT", "folder")

_ALIASES = {
    "uav123": "UAV123", "uav": "UAV123",
    "uav123_10fps": "UAV123_10fps", "uav123@10fps": "UAV123_10fps", "uav10fps": "UAV123_10fps",
    "uav10": "UAV123_10fps",
    "uav20l": "UAV20L", "uav123_20l": "UAV20L", "uav20": "UAV20L",
    "dtb70": "DTB70", "dtb": "DTB70",
    "uavdt": "UAVDT",
    "visdrone": "VisDrone", "visdrone-sot": "VisDrone", "visdrone_sot": "VisDrone",
    "otb100": "OTB100", "otb": "OTB100", "otb2015": "OTB100",
    "got10k_val": "GOT10k_val", "got10k": "GOT10k_val", "got-10k_val": "GOT10k_val",
    "lasot": "LaSOT", "lasot_test": "LaSOT",
    "folder": "folder",
}


@dataclass
class Sequence:
    """One sequence of a benchmark."""

    name: str
    frame_paths: List[Path]
    ground_truth: np.ndarray                 # (N, 4) float, NaN where absent
    attributes: Tuple[str, ...] = ()
    absent: Optional[np.ndarray] = None      # (N,) bool, from the benchmark's own flags
    annotation_path: Optional[Path] = None

    def __len__(self) -> int:
        return len(self.ground_truth)


@dataclass
class Benchmark:
    """A benchmark: its canonical name, where it was read from, and its sequences in order."""

    name: str
    root: Path
    sequences: List[Sequence]
    layout: str = ""
    attribute_names: Dict[str, str] = field(default_factory=dict)
    complete: bool = True                    # all sequences of the benchmark are present
    base: str = ""                           # the benchmark a derived one (TRE segments) comes from

    @property
    def dataset(self) -> str:
        """The benchmark whose conventions apply (``name`` itself unless derived)."""
        return self.base or self.name

    def __iter__(self) -> Iterator[Sequence]:
        return iter(self.sequences)

    def __len__(self) -> int:
        return len(self.sequences)

    def __getitem__(self, name: str) -> Sequence:
        for sequence in self.sequences:
            if sequence.name == name:
                return sequence
        raise KeyError(name)

    @property
    def names(self) -> List[str]:
        return [s.name for s in self.sequences]


def canonical_name(name: str) -> str:
    """The canonical dataset name for ``name`` (case-insensitive, a few aliases)."""
    key = name.strip().lower()
    if key in _ALIASES:
        return _ALIASES[key]
    raise InputError(f"unknown dataset {name!r} (known: {', '.join(DATASETS)})")


@lru_cache(maxsize=None)
def load_table(file_name: str) -> dict:
    """A JSON table shipped in ``hift/evaluation/tables``."""
    path = TABLES / file_name
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"{path}: package table missing or broken ({error})") from None


def _read_gt(path: Path) -> np.ndarray:
    return read_boxes(path, warn_nan=False)


def _images(folder: Path) -> List[Path]:
    """The frames of ``folder`` in the order every hift command uses (:func:`list_frames`: hidden
    files skipped, digits by value, so ``2.jpg`` comes before ``10.jpg``); for the benchmarks'
    zero-padded names this is the plain name order of HiFT's toolkits; [] when there is none."""
    if not any(is_frame_file(p) for p in folder.iterdir()):
        return []  # the callers say how many frames the ground truth wanted
    return list_frames(folder)


def _first_frames(folder: Path, n: int, sequence: str) -> List[Path]:
    """The first ``n`` frames of ``folder`` in :func:`_images` order (HiFT's toolkits take the
    first ``n`` files of the sorted listing, the same for zero-padded names)."""
    if not folder.is_dir():
        raise InputError(f"{sequence}: no frame folder {folder}")
    files = _images(folder)
    if len(files) < n:
        raise InputError(f"{sequence}: {folder} holds {len(files)} frames, the ground truth has {n}")
    return files[:n]


def _range_frames(folder: Path, start: int, end: int, sequence: str, pattern: str = "{:06d}.jpg") -> List[Path]:
    paths = [folder / pattern.format(i) for i in range(start, end + 1)]
    for path in (paths[0], paths[-1]):
        if not path.is_file():
            raise InputError(f"{sequence}: missing frame {path} (frames {start}-{end} of {folder})")
    return paths


def _suggest(name: str, candidates: Seq[str]) -> str:
    """`` (did you mean A, B?)`` for the names of ``candidates`` closest to ``name``, or ``""``."""
    by_key = {c.lower(): c for c in candidates}
    close = difflib.get_close_matches(name.lower(), list(by_key), n=3, cutoff=0.6)
    return f" (did you mean {', '.join(by_key[c] for c in close)}?)" if close else ""


def _resolve(name: str, candidates: Seq[str]) -> Optional[str]:
    """``name`` as spelled in ``candidates``: itself, else its only match without regard to case."""
    if name in candidates:
        return name
    matches = [c for c in candidates if c.lower() == name.lower()]
    return matches[0] if len(matches) == 1 else None


def _match_known(found: Seq[str], known: Seq[str], dataset: str, where: Path) -> Dict[str, str]:
    """``{sequence: name on disk}`` for the names ``found`` on disk that are sequences of
    ``dataset`` (``known``), matched without regard to case, sorted by sequence name. A name that
    is no sequence of the benchmark is left out with a warning naming it (scoring it would change
    the benchmark's mean); two names for one sequence (``Gull2`` and ``gull2``) are an InputError."""
    by_key = {k.lower(): k for k in known}
    matched: Dict[str, str] = {}
    extra: List[str] = []
    for name in found:
        sequence = name if name in known else by_key.get(name.lower())
        if sequence is None:
            extra.append(name)
        elif sequence in matched:
            raise InputError(f"{dataset}: {where} holds {matched[sequence]!r} and {name!r}, both sequence "
                             f"{sequence}; keep one")
        else:
            matched[sequence] = name
    if extra and matched:
        warnings.warn(ResultWarning(f"{dataset}: {where} holds {len(extra)} name(s) that are no {dataset} "
                                    f"sequence, left out: {some_names(extra)}"))
    return {name: matched[name] for name in sorted(matched)}


def _select(available: Seq[str], known: Optional[Seq[str]], select: Optional[Seq[str]],
            dataset: str, root: Path, expected: str) -> Tuple[List[str], bool]:
    """Sequence names to read: ``select`` if given (each must exist; matched without regard to
    case where that is unambiguous, a repeated name read once), else all available."""
    if select:
        names: List[str] = []
        for asked in select:
            name = _resolve(asked, known) if known is not None else _resolve(asked, available)
            if name is None and known is not None:
                raise InputError(f"{dataset}: no sequence {asked!r} in this benchmark{_suggest(asked, known)}")
            if name is None or name not in available:
                raise InputError(f"{dataset}: sequence {asked!r} not found under {root} (expected {expected})"
                                 f"{_suggest(asked, available)}")
            if name not in names:
                names.append(name)
        return names, known is not None and set(known) <= set(names)
    if not available:
        raise InputError(f"{dataset}: no sequences under {root} (expected {expected})")
    complete = known is None or set(known) <= set(available)
    if not complete:
        warnings.warn(ResultWarning(
            f"{dataset}: {root} holds {len([a for a in available if a in known])} of {len(known)} sequences; "
            "scores are not comparable with the full benchmark"))
    return list(available), complete


def _txt_names(folder: Path, suffix: str = ".txt") -> List[str]:
    if not folder.is_dir():
        return []
    return sorted(p.name[: -len(suffix)] for p in folder.iterdir()
                  if p.is_file() and p.name.endswith(suffix) and not p.name.startswith("."))


# --- UAV123 family ---------------------------------------------------------------------------

_UAV_FRAMES = {"UAV123": "UAV123", "UAV123_10fps": "UAV123_10fps", "UAV20L": "UAV123"}


def _read_uav(dataset: str, root: Path, select, frames: bool) -> Benchmark:
    table = load_table(f"{dataset}_frames.json")
    known = list(table)
    attributes = load_table("UAV123_attributes.json") if dataset != "UAV20L" else {}
    names = load_table("UAV123_attribute_names.json") if dataset != "UAV20L" else {}
    layouts = [
        ("official", root / "anno" / dataset, root / "data_seq" / _UAV_FRAMES[dataset]),
        ("flattened", root / "anno", root / "data_seq"),
        ("annotations", root, None),
    ]
    expected = (f"{root}/anno/{dataset}/<seq>.txt (official layout), {root}/anno/<seq>.txt "
                f"(HiFT's flattened layout) or {root}/<seq>.txt (annotations only)")
    lowered = {k.lower() for k in known}
    for layout, anno_dir, frame_dir in layouts:
        if any(n.lower() in lowered for n in _txt_names(anno_dir)):
            break
    else:
        raise InputError(f"{dataset}: no annotation files found; expected {expected}")
    on_disk = _match_known(_txt_names(anno_dir), known, dataset, anno_dir)
    chosen, complete = _select(list(on_disk), known, select, dataset, root, expected)
    sequences = []
    for name in chosen:
        path = anno_dir / f"{on_disk[name]}.txt"
        gt = _read_gt(path)
        entry = table[name]
        length = entry["end_frame"] - entry["start_frame"] + 1
        if len(gt) != length:
            raise InputError(f"{path}: {len(gt)} boxes, but {dataset} sequence {name} has {length} frames")
        paths: List[Path] = []
        if frames:
            if frame_dir is None:
                raise InputError(f"{dataset}: {root} holds only annotations; frames are expected in "
                                 f"{root}/data_seq/{_UAV_FRAMES[dataset]}/<folder>/ or {root}/data_seq/<seq>/")
            if layout == "official":
                paths = _range_frames(frame_dir / entry["folder"], entry["start_frame"], entry["end_frame"], name)
            else:
                paths = _first_frames(frame_dir / on_disk[name], len(gt), name)
        sequences.append(Sequence(name, paths, gt, tuple(attributes.get(name, ())), None, path))
    return Benchmark(dataset, root, sequences, layout, dict(names), complete)


# --- DTB70 -----------------------------------------------------------------------------------

def _read_dtb70(dataset: str, root: Path, select, frames: bool) -> Benchmark:
    attributes = load_table("DTB70_attributes.json")
    names = load_table("DTB70_attribute_names.json")
    known = list(attributes)
    official = sorted(p.parent.name for p in root.glob("*/groundtruth_rect.txt")) if root.is_dir() else []
    expected = f"{root}/<Seq>/img/*.jpg with {root}/<Seq>/groundtruth_rect.txt, or {root}/<Seq>.txt"
    lowered = {k.lower() for k in known}
    if any(n.lower() in lowered for n in official):
        layout, on_disk = "official", _match_known(official, known, dataset, root)
    else:
        layout, on_disk = "annotations", _match_known(_txt_names(root), known, dataset, root)
        if not on_disk:
            found = f" ({len(official)} folders with groundtruth_rect.txt, none a DTB70 sequence)" if official else ""
            raise InputError(f"DTB70: no sequences found{found}; expected {expected}")
    chosen, complete = _select(list(on_disk), known, select, dataset, root, expected)
    sequences = []
    for name in chosen:
        disk = on_disk[name]
        path = root / disk / "groundtruth_rect.txt" if layout == "official" else root / f"{disk}.txt"
        gt = _read_gt(path)
        paths: List[Path] = []
        if frames:
            if layout != "official":
                raise InputError(f"DTB70: {root} holds only annotations; frames are expected in {root}/<Seq>/img/")
            paths = _first_frames(root / disk / "img", len(gt), name)
        sequences.append(Sequence(name, paths, gt, tuple(attributes.get(name, ())), None, path))
    return Benchmark(dataset, root, sequences, layout, dict(names), complete)


# --- UAVDT, VisDrone: annotation folder + frame folder -----------------------------------------

def _read_paired(dataset: str, root: Path, select, frames: bool,
                 anno_options: List[Tuple[Path, str]], frame_options: List[Path]) -> Benchmark:
    """Sequences named by annotation files ``<dir>/<seq><suffix>``; frames in one of ``frame_options``."""
    expected = " or ".join(f"{d}/<seq>{s}" for d, s in anno_options)
    for anno_dir, suffix in anno_options:
        available = _txt_names(anno_dir, suffix)
        if available:
            break
    else:
        raise InputError(f"{dataset}: no annotation files found; expected {expected}")
    chosen, complete = _select(available, None, select, dataset, root, expected)
    sequences = []
    for name in chosen:
        path = anno_dir / f"{name}{suffix}"
        gt = _read_gt(path)
        paths: List[Path] = []
        if frames:
            folder = next((d / name for d in frame_options if (d / name).is_dir()), None)
            if folder is None:
                raise InputError(f"{dataset}: no frames for {name}; expected "
                                 + " or ".join(f"{d}/{name}/" for d in frame_options))
            paths = _first_frames(folder, len(gt), name)
        sequences.append(Sequence(name, paths, gt, (), None, path))
    return Benchmark(dataset, root, sequences, "", {}, complete)


def _read_uavdt(dataset: str, root: Path, select, frames: bool) -> Benchmark:
    annos = [(root / "anno", "_gt.txt"), (root / "anno", ".txt"), (root, "_gt.txt"), (root, ".txt")]
    return _read_paired(dataset, root, select, frames, annos,
                        [root / "data_seq", root / "UAV-benchmark-S", root])


def _read_visdrone(dataset: str, root: Path, select, frames: bool) -> Benchmark:
    annos = [(root / "annotations", ".txt"), (root / "anno", ".txt"), (root, ".txt")]
    return _read_paired(dataset, root, select, frames, annos,
                        [root / "sequences", root / "data_seq", root])


# --- OTB100 ----------------------------------------------------------------------------------

def _read_otb(dataset: str, root: Path, select, frames: bool) -> Benchmark:
    ranges = load_table("OTB100_frames.json")
    entries: Dict[str, Path] = {}
    if root.is_dir():
        for folder in sorted(p for p in root.iterdir() if p.is_dir()):
            files = sorted(folder.glob("groundtruth_rect*.txt"))
            files = [f for f in files if f.read_text().strip()]  # Human4's .1 file is empty
            for f in files:
                parts = f.name.split(".")
                name = folder.name if len(parts) == 2 else f"{folder.name}-{parts[1]}"
                entries[name] = f
    layout = "official"
    if not entries:
        layout = "annotations"
        entries = {n: root / f"{n}.txt" for n in _txt_names(root)}
    expected = f"{root}/<Seq>/img/*.jpg with {root}/<Seq>/groundtruth_rect.txt, or {root}/<Seq>.txt"
    chosen, complete = _select(sorted(entries), None, select, dataset, root, expected)
    sequences = []
    for name in chosen:
        path = entries[name]
        gt = _read_gt(path)
        paths: List[Path] = []
        if frames:
            if layout != "official":
                raise InputError(f"OTB100: {root} holds only annotations; frames are expected in {root}/<Seq>/img/")
            folder = path.parent / "img"
            if not folder.is_dir():
                raise InputError(f"{name}: no frame folder {folder}")
            files = _images(folder)
            entry = ranges.get(path.parent.name)
            if entry is not None:
                files = files[entry["start_frame"] - 1: entry["end_frame"]]
            if len(files) < len(gt):
                raise InputError(f"{name}: {folder} holds {len(files)} frames, the ground truth has {len(gt)}")
            paths = files[: len(gt)]
        sequences.append(Sequence(name, paths, gt, (), None, path))
    return Benchmark(dataset, root, sequences, layout, {}, complete)


# --- GOT-10k val, LaSOT test: one folder per sequence with flags --------------------------------

def _read_flags(path: Path, n: int) -> np.ndarray:
    """0/1 flags, one per frame, separated by commas or white space."""
    try:
        values = [v for v in path.read_text().replace(",", " ").split()]
        flags = np.asarray([int(float(v)) for v in values], dtype=np.int64) != 0
    except (OSError, ValueError):
        raise InputError(f"{path}: expected one 0/1 flag per frame") from None
    if len(flags) != n:
        raise InputError(f"{path}: {len(flags)} flags for {n} ground-truth frames")
    return flags


def _with_absent(gt: np.ndarray, absent: Optional[np.ndarray]) -> np.ndarray:
    if absent is not None and absent.any():
        gt = gt.copy()
        gt[absent] = np.nan
    return gt


def _read_got10k(dataset: str, root: Path, select, frames: bool) -> Benchmark:
    base = root / "val" if (root / "val").is_dir() else root
    listing = base / "list.txt"
    if listing.is_file():
        available = [line.strip() for line in listing.read_text().splitlines() if line.strip()]
    else:
        available = sorted(p.parent.name for p in base.glob("*/groundtruth.txt"))
    expected = f"{base}/GOT-10k_Val_xxxxxx/groundtruth.txt"
    if not available:
        raise InputError(f"GOT10k_val: no sequences found; expected {expected}")
    chosen, complete = _select(available, None, select, dataset, root, expected)
    sequences = []
    for name in chosen:
        folder = base / name
        path = folder / "groundtruth.txt"
        gt = _read_gt(path)
        absent = _read_flags(folder / "absence.label", len(gt)) if (folder / "absence.label").is_file() else None
        paths = _first_frames(folder, len(gt), name) if frames else []
        sequences.append(Sequence(name, paths, _with_absent(gt, absent), (), absent, path))
    return Benchmark(dataset, root, sequences, "official", {}, complete)


def _read_lasot(dataset: str, root: Path, select, frames: bool) -> Benchmark:
    folders: Dict[str, Path] = {}
    if root.is_dir():
        for path in sorted(root.glob("*/groundtruth.txt")) + sorted(root.glob("*/*/groundtruth.txt")):
            folders.setdefault(path.parent.name, path.parent)
    listing = root / "testing_set.txt"
    available = sorted(folders)
    if listing.is_file():
        test = [line.strip() for line in listing.read_text().splitlines() if line.strip()]
        available = [n for n in test if n in folders]
    expected = f"{root}/<class>/<class>-<n>/groundtruth.txt (and {root}/testing_set.txt for the test split)"
    if not available:
        raise InputError(f"LaSOT: no sequences found; expected {expected}")
    chosen, complete = _select(available, None, select, dataset, root, expected)
    sequences = []
    for name in chosen:
        folder = folders[name]
        path = folder / "groundtruth.txt"
        gt = _read_gt(path)
        absent = None
        for flag_file in ("full_occlusion.txt", "out_of_view.txt"):
            if (folder / flag_file).is_file():
                flags = _read_flags(folder / flag_file, len(gt))
                absent = flags if absent is None else (absent | flags)
        paths = _first_frames(folder / "img", len(gt), name) if frames else []
        sequences.append(Sequence(name, paths, _with_absent(gt, absent), (), absent, path))
    return Benchmark(dataset, root, sequences, "official", {}, complete)


def _read_folder(dataset: str, root: Path, select, frames: bool) -> Benchmark:
    entries: Dict[str, Path] = {}
    without: List[str] = []
    if root.is_dir():
        for folder in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
            for gt_name in ("groundtruth.txt", "groundtruth_rect.txt"):
                if (folder / gt_name).is_file():
                    entries[folder.name] = folder / gt_name
                    break
            else:
                without.append(folder.name)
    expected = f"{root}/<seq>/img/* (or images in {root}/<seq>/) with groundtruth.txt or groundtruth_rect.txt"
    if not entries:
        raise InputError(f"folder: no sequences found; expected {expected}")
    if without and not select:  # a sequence left out without a word would change the mean
        warnings.warn(ResultWarning(f"folder: {len(without)} folder(s) of {root} without groundtruth.txt or "
                                    f"groundtruth_rect.txt, left out: {some_names(without)}"))
    chosen, complete = _select(sorted(entries), None, select, dataset, root, expected)
    sequences = []
    for name in chosen:
        path = entries[name]
        gt = _read_gt(path)
        paths: List[Path] = []
        if frames:
            folder = path.parent / "img" if (path.parent / "img").is_dir() else path.parent
            paths = _first_frames(folder, len(gt), name)
            if len(_images(folder)) != len(gt):  # a folder of one's own: every frame is meant to be tracked
                raise InputError(f"{name}: {folder} holds {len(_images(folder))} frames, the ground truth "
                                 f"{path} has {len(gt)} rows")
        sequences.append(Sequence(name, paths, gt, (), None, path))
    return Benchmark(dataset, root, sequences, "folder", {}, complete)


_READERS: Dict[str, Callable[..., Benchmark]] = {
    "UAV123": _read_uav, "UAV123_10fps": _read_uav, "UAV20L": _read_uav,
    "DTB70": _read_dtb70, "UAVDT": _read_uavdt, "VisDrone": _read_visdrone, "OTB100": _read_otb,
    "GOT10k_val": _read_got10k, "LaSOT": _read_lasot, "folder": _read_folder,
}


def parse_sequence_list(values: Union[None, str, Seq[str]]) -> Optional[List[str]]:
    """``--sequences a,b`` (possibly repeated) as a list of names, or None when not given. Given
    but naming no sequence (``--sequences ""``, say from an empty shell variable) is an
    InputError: read as "not given" it would run or score the whole benchmark."""
    if values is None or (not isinstance(values, str) and len(values) == 0):
        return None
    if isinstance(values, str):
        values = [values]
    names = [n.strip() for v in values for n in v.split(",") if n.strip()]
    if not names:
        raise InputError(f"--sequences names no sequence ({', '.join(repr(v) for v in values)}); "
                         "give A,B or leave the option out")
    return names


def load_benchmark(dataset: str, root: Union[str, Path], sequences: Union[None, str, Seq[str]] = None,
                   frames: bool = True) -> Benchmark:
    """Read benchmark ``dataset`` from ``root``; ``frames=False`` reads only annotations."""
    name = canonical_name(dataset)
    root = Path(root)
    if not root.exists():
        raise InputError(f"{name}: no such folder {root}")
    if not root.is_dir():
        raise InputError(f"{name}: {root} is not a folder")
    return _READERS[name](name, root, parse_sequence_list(sequences), frames)


def segment_starts(ground_truth: np.ndarray, count: int) -> List[int]:
    """0-based first frames of the ``count`` runs of OTB's temporal robustness evaluation (TRE; Wu et
    al., CVPR 2013): frame ``floor(k n / count)`` for k = 0 .. count - 1, each moved forward to the
    next frame with a valid box (finite, w and h > 0), duplicates dropped."""
    valid = np.all(np.isfinite(ground_truth), axis=1) & (ground_truth[:, 2] > 0) & (ground_truth[:, 3] > 0)
    n = len(ground_truth)
    starts: List[int] = []
    for k in range(count):
        candidates = np.flatnonzero(valid[k * n // count:]) + k * n // count
        if candidates.size and int(candidates[0]) not in starts:
            starts.append(int(candidates[0]))
    return starts


def temporal_segments(benchmark: Benchmark, count: int) -> Benchmark:
    """The TRE benchmark of ``benchmark``: every sequence becomes the runs from each of its
    :func:`segment_starts` to its last frame, named ``<seq>_from<first frame, 1-based, 4 digits>``.
    The result is named ``<name>_TRE<count>`` (its results sit apart from the one-pass ones) and
    keeps ``benchmark``'s scoring conventions. Each run is scored like a sequence, so a report's
    mean weighs every run the same."""
    if count < 2:
        raise InputError(f"{benchmark.name}: TRE needs at least 2 runs per sequence, got {count}")
    segments, fewer = [], []
    for sequence in benchmark:
        starts = segment_starts(sequence.ground_truth, count)
        if len(starts) < count:  # said, not silently run with fewer
            fewer.append(f"{sequence.name} {len(starts)}")
        for start in starts:
            segments.append(Sequence(
                f"{sequence.name}_from{start + 1:04d}", sequence.frame_paths[start:],
                sequence.ground_truth[start:], sequence.attributes,
                None if sequence.absent is None else sequence.absent[start:], None))
    if fewer:
        warnings.warn(ResultWarning(f"--segments {count}: {len(fewer)} sequences have fewer start frames and run "
                                    f"fewer segments ({', '.join(fewer[:3])}{', ...' if len(fewer) > 3 else ''})"))
    return Benchmark(f"{benchmark.name}_TRE{count}", benchmark.root, segments, benchmark.layout,
                     dict(benchmark.attribute_names), benchmark.complete, benchmark.dataset)
