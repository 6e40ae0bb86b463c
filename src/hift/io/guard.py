"""The output guard: every command checks its outputs against its inputs before any work.

Rules (each broken rule is one :class:`~hift.errors.InputError` line, exit 2):

- an output may not resolve (``realpath``, links followed; or the same file by device and inode)
  to any input: frames, a video, weights, a config, annotations, the results being scored;
- an output may not lie inside an input dataset folder (a benchmark, training or calibration
  data, a results folder being scored), nor be one;
- nor may it lie inside a folder whose files are inputs (a frame folder given as SOURCE, an
  exported model, a peer tracker's model folder), whatever its name and whether or not it exists
  yet; the line says whether it is one of the input files, or an image a frame folder would read;
- a dangling or looping symbolic link, as the output or as a folder above it, is refused: it is
  never followed to create folders;
- an output file may not be an existing folder, an output folder not an existing file, and no two
  outputs of one command may be one file;
- names the user gives for folders (``--name``, tracker names) are single path components.

:func:`guard_command` knows which arguments of each command are inputs and outputs, so that a
command calls it in one line at the start of its ``run``.
"""

from __future__ import annotations

import os
import unicodedata
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from hift.errors import InputError
from hift.io.special import refuse_broken_links

Labelled = Sequence[Tuple[str, Optional[object]]]  # (what the path is, e.g. "--out"; the path or None)
# (what the folder is, the folder or None, suffixes of the files in it that are read as inputs)
Contents = Sequence[Tuple[str, Optional[object], Tuple[str, ...]]]
NAME_LIMIT = 255  # bytes, the usual file-name limit


def check_name(name: str, what: str = "--name") -> str:
    """``name`` if it is one path component a folder may be named (no ``/`` or ``\\``, not ``.`` or
    ``..``, no NUL or other control character, not empty or blank, at most 255 bytes); else InputError."""
    text = str(name)
    problem = None
    if not text.strip():
        problem = "is empty"
    elif text in (".", ".."):
        problem = "is not a folder name"
    elif "/" in text or "\\" in text:
        problem = "contains a path separator"
    elif any(unicodedata.category(ch) == "Cc" for ch in text):
        problem = "contains a control character"
    elif len(os.fsencode(text)) > NAME_LIMIT:
        problem = f"is longer than {NAME_LIMIT} bytes"
    if problem:
        raise InputError(f"{what} {text!r}: {problem}; give a single folder name (letters, digits, - _ . and spaces)")
    return text


def _present(items: Labelled) -> List[Tuple[str, str]]:
    """The (label, path) pairs with a path, standard output (``-``) left out."""
    return [(label, os.fspath(path)) for label, path in items if path not in (None, "") and str(path) != "-"]


def _real(path: str) -> str:
    return os.path.realpath(os.path.abspath(path))


def _same_file(a: str, b: str) -> bool:
    """Whether two paths name one file: the same real path, or the same device and inode (a hard link)."""
    if _real(a) == _real(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _inside(path: str, folder: str) -> bool:
    """Whether ``path`` (real path) is ``folder`` or lies under it."""
    real, root = _real(path), _real(folder)
    return real == root or real.startswith(root.rstrip(os.sep) + os.sep)


def _check_against_inputs(label: str, path: str, inputs, input_folders) -> None:
    for input_label, input_path in inputs:
        if os.path.lexists(input_path) and _same_file(path, input_path):
            raise InputError(f"{label} {path}: is the input {input_label} {input_path}; refusing to overwrite "
                             "an input (write elsewhere)")
    for folder_label, folder in input_folders:
        if os.path.isdir(folder) and _inside(path, folder):
            raise InputError(f"{label} {path}: lies inside the input {folder_label} {folder}; refusing to write "
                             "into an input folder (write elsewhere)")


def _check_against_contents(label: str, path: str, contents: Contents) -> None:
    """InputError when ``path`` is, or lies anywhere inside, one of the folders of input files
    (existing or not: a new file there could be read with them, a new folder could hold more)."""
    for folder_label, folder, suffixes in contents:
        if not (folder and os.path.isdir(str(folder)) and _inside(path, str(folder))):
            continue
        if _real(path) == _real(str(folder)):
            raise InputError(f"{label} {path}: is the input {folder_label} {folder}; write elsewhere")
        if os.path.isfile(path):
            raise InputError(f"{label} {path}: is a file of the input {folder_label} {folder}; refusing to overwrite "
                             "an input (write elsewhere)")
        if Path(path).suffix.lower() in suffixes:
            raise InputError(f"{label} {path}: would be read as part of the input {folder_label} {folder} (its "
                             f"{Path(path).suffix} files are); write elsewhere")
        raise InputError(f"{label} {path}: lies inside the input {folder_label} {folder}; refusing to write into "
                         "an input folder (write elsewhere)")


def _refuse_shared_outputs(outputs: List[Tuple[str, str]]) -> None:
    """InputError when two outputs of one command are one file (``--out v.mp4 --save-video v.mp4``,
    ``--json r --markdown r``): the second write would replace the first."""
    for index, (label, path) in enumerate(outputs):
        for other_label, other in outputs[:index]:
            if _same_file(path, other):
                raise InputError(f"{label} {path}: is also {other_label} {other}; give each output its own path")


def _check_output_file(label: str, path: str) -> None:
    from hift.io.atomic import check_writable

    if os.path.isdir(path):
        raise InputError(f"{label} {path}: is a folder, not a file")
    check_writable(path, label)


def _check_output_folder(label: str, path: str) -> None:
    if os.path.exists(path) and not os.path.isdir(path):
        raise InputError(f"{label} {path}: exists and is not a folder")
    _check_parents(label, path)
    if os.path.isdir(path) and not os.access(path, os.W_OK | os.X_OK):
        raise InputError(f"{label} {path}: the folder is not writable")


def _check_parents(label: str, path: str) -> None:
    """InputError when the nearest existing folder above ``path`` is a file, or one where no
    folder can be made (no permission, a read-only file system): the output folder cannot be made."""
    if os.path.isdir(path):
        return
    for parent in Path(os.path.abspath(path)).parents:
        if os.path.exists(parent):
            if not os.path.isdir(parent):
                raise InputError(f"{label} {path}: cannot create the output folder ({parent} is a file, not a folder)")
            if not os.access(parent, os.W_OK | os.X_OK):  # access() also says EROFS, for root too
                raise InputError(f"{label} {path}: cannot create the output folder ({parent} is not writable)")
            return


def guard(files: Labelled = (), folders: Labelled = (), inputs: Labelled = (), input_folders: Labelled = (),
          input_contents: Contents = (), writable: bool = True) -> None:
    """Check output ``files`` and ``folders`` against the ``inputs`` (files), ``input_folders``
    (datasets) and ``input_contents`` (folders of input files; see the module rules); raises
    InputError on the first broken rule, writes nothing but the
    parent folders of output files (as :func:`hift.io.atomic.check_writable` does). Without
    ``writable``, whether the outputs can be written is left to the writes themselves."""
    inputs, input_folders = _present(inputs), _present(input_folders)
    for label, path in _present(files) + _present(folders):
        refuse_broken_links(path, label)
    _refuse_shared_outputs(_present(files) + _present(folders))
    if writable:
        for label, path in _present(folders):
            _check_output_folder(label, path)
    for label, path in _present(files) + _present(folders):
        _check_against_inputs(label, path, inputs, input_folders)
        _check_against_contents(label, path, input_contents)
    if writable:
        for label, path in _present(files):
            _check_output_file(label, path)


MIN_FRAME_SIDE = 10  # pixels: the tracker's smallest box (its min_size); a smaller frame cannot hold it


def _box_text(box) -> str:
    return ",".join(f"{v:g}" for v in box)


def _at_least_a_pixel(low: float, high: float, limit: int) -> Tuple[float, float]:
    """The span [low, high) inside [0, limit), widened to the nearest whole pixel toward the
    frame's inside where less than one is in it (0.5 px inside the right edge: the last column)."""
    if high - low < 1:
        low = min(low, limit - 1.0)
        high = low + 1.0
    return low, high


def fit_init_box(box, frame_shape, what: str = "--init", where: str = "the first frame"):
    """``box`` (x, y, w, h, 0-based pixels) fitted to a frame of ``frame_shape`` (height, width, ...):
    (the box, a note or None). A box reaching outside the frame is clipped to it, and the note says
    so; one with less than a pixel inside the frame along a side is clipped to the nearest pixel
    there. A frame with a side under :data:`MIN_FRAME_SIDE` is tracked, and the note says that its
    boxes may reach outside it. A box that misses the frame, or has no pixel, is returned as it is,
    for the tracker's own check to refuse."""
    height, width = int(frame_shape[0]), int(frame_shape[1])
    x, y, w, h = (float(v) for v in box)
    x0, y0, x1, y1 = max(x, 0.0), max(y, 0.0), min(x + w, float(width)), min(y + h, float(height))
    notes = []
    fitted = (x, y, w, h)
    if w >= 1 and h >= 1 and x1 > x0 and y1 > y0:
        sliver = x1 - x0 < 1 or y1 - y0 < 1
        x0, x1 = _at_least_a_pixel(x0, x1, width)
        y0, y1 = _at_least_a_pixel(y0, y1, height)
        if (x0, y0, x1 - x0, y1 - y0) != fitted:
            fitted = (x0, y0, x1 - x0, y1 - y0)
            how = "has less than a pixel inside" if sliver else "reaches outside"
            notes.append(f"{what} {_box_text(box)} {how} {where} ({width}x{height} pixels); clipped to "
                         f"{_box_text(fitted)}")
    if min(height, width) < MIN_FRAME_SIDE:
        notes.append(f"{where} is {width}x{height} pixels, smaller than the tracker's smallest box "
                     f"({MIN_FRAME_SIDE} pixels): its boxes may reach outside the frames")
    return fitted, "; ".join(notes) or None


# ---------------------------------------------------------------------------------------------
# Which arguments of each command are inputs and outputs

PEER_INPUTS = ("nano_dir", "nano_backbone", "nano_head", "nano3_dir", "vit_dir")


def _arg(args, name: str):
    return getattr(args, name, None)


def _source(label: str, source) -> Tuple[Labelled, Contents]:
    """(input files, folders of input files) of a frame source: a file is an input; a folder's
    files and images (those of its img/ too) are."""
    from hift.io.frames import IMAGE_SUFFIXES

    if source is None or not os.path.lexists(str(source)):
        return [], []  # a camera index, a stream URL, or nothing
    return ([], [(label, source, IMAGE_SUFFIXES)]) if os.path.isdir(str(source)) else ([(label, source)], [])


def _weights(args) -> Labelled:
    from hift.io.checkpoint import default_weights_path

    weights = _arg(args, "weights")
    if weights and os.path.isdir(str(weights)):
        return []  # an exported ONNX folder: listed among the input folders
    return [("--weights", weights or default_weights_path())]


def _peer_inputs(args) -> Tuple[Labelled, Contents]:
    """(model files, model folders) of the peer trackers' options."""
    files, folders = [], []
    for name in PEER_INPUTS:
        value, label = _arg(args, name), f"--{name.replace('_', '-')}"
        if value and os.path.isdir(str(value)):
            folders.append((label, value, ()))
        elif value:
            files.append((label, value))
    return files, folders


def _weights_folder(args) -> Contents:
    """An exported model folder given as ``--weights``: its files are inputs."""
    weights = _arg(args, "weights")
    return [("--weights", weights, ())] if weights and os.path.isdir(str(weights)) else []


def _track(args) -> Dict:
    files, folders = _source("SOURCE", args.source)
    written = [("--boxes", args.boxes), ("--save-video", args.save_video)] + list(_arg(args, "out_files") or ())
    return dict(files=written, folders=[("--out", args.out)],  # out_files: those made inside --out
                inputs=files + _weights(args), input_contents=folders + _weights_folder(args))


def _demo(args) -> Dict:
    files, folders = _source("--source", args.source)
    return dict(folders=[("--out", args.out)], inputs=files + _weights(args),
                input_contents=folders + _weights_folder(args))


def _bench(args) -> Dict:
    peer_files, peer_folders = _peer_inputs(args)
    return dict(files=[("--json", args.json)], inputs=_weights(args) + peer_files,
                input_contents=peer_folders + _weights_folder(args))


def _export(args) -> Dict:
    out = [("OUT", args.out_dir)]
    inputs = _weights(args)
    kind = dict(inputs=inputs, input_folders=[("--calibration-data", _arg(args, "calibration_data"))],
                input_contents=_weights_folder(args))
    return dict(files=out, **kind) if args.format == "checkpoint" else dict(folders=out, **kind)


# what ``hift train --overwrite`` removes from --out (hift.cli.train_cmd.RUN_FILES)
TRAIN_RUN_FILES = ("config.yaml", "train_log.csv", "validation.csv", "checkpoints", "tensorboard")


def _train_inputs_of_args(args) -> Tuple[Labelled, Optional[object]]:
    """(the config file and ``--resume`` checkpoint given, ``--out``) of ``hift train``."""
    config = _arg(args, "config")
    inputs = [("--config", config)] if config and os.path.isfile(str(config)) else []
    resume = _arg(args, "resume")
    if resume:
        inputs.append(("--resume", resume))
    return inputs, _arg(args, "out")


def _train(args) -> Dict:
    inputs, out = _train_inputs_of_args(args)
    _refuse_overwriting_inputs(args, out, inputs)
    return dict(folders=[("--out", out)], inputs=inputs)


def _refuse_overwriting_inputs(args, out, inputs: Labelled) -> None:
    """InputError when ``hift train --overwrite`` would remove one of ``inputs``: it deletes the
    run's files in ``out`` (:data:`TRAIN_RUN_FILES`)."""
    if not (out and _arg(args, "overwrite")):
        return
    removed = [os.path.join(str(out), name) for name in TRAIN_RUN_FILES]
    for label, path in inputs:
        if any(_inside(str(path), run_file) for run_file in removed):
            raise InputError(f"--overwrite would remove the input {label} {path}, inside --out {out}; copy it "
                             "out first")


def _config_path(value, base_dir) -> Path:
    """A path of a training config: ``~`` expanded, relative ones taken from ``base_dir`` (the
    config file's folder; the current directory for presets), as training reads them."""
    path = Path(str(value)).expanduser()
    return path if path.is_absolute() else Path(base_dir) / path


# The training config's keys that name files or folders training reads, one table for the guard
# and for ``hift.training.config.with_absolute_paths``: a data source's (``data.sources.N.<key>``),
# the validation clips' folder, and the weights a run starts from or distils from, as
# (section or None for a top-level key, key).
SOURCE_PATH_KEYS = ("root", "annotation", "split")
VALIDATION_ROOT_KEY = ("validation", "root")
WEIGHTS_PATH_KEYS = ((None, "init_weights"), (None, "init_backbone"), ("model", "backbone_weights"),
                     ("distillation", "teacher_weights"))


def config_key_value(config, section: Optional[str], key: str):
    """The value at ``section.key`` (``key`` alone when ``section`` is None) of a dataclass config."""
    return getattr(config if section is None else getattr(config, section), key)


def train_inputs(config, base_dir) -> Tuple[Labelled, Labelled]:
    """(input files, input dataset folders) a training config names: each data source's root
    (or, for image sources without one, its annotation's folder, where the images are), its
    annotation and split files, ``validation.root`` and the weights it starts from."""
    files, folders = [], []
    for index, source in enumerate(config.data.sources):
        where = f"data.sources.{index}"
        if source.root:
            folders.append((f"{where}.root", _config_path(source.root, base_dir)))
        if source.annotation:
            annotation = _config_path(source.annotation, base_dir)
            files.append((f"{where}.annotation", annotation))
            if not source.root and source.kind in ("image_boxes", "images"):
                folders.append((f"{where}.annotation's folder", annotation.parent))
        if source.split:
            files.append((f"{where}.split", _config_path(source.split, base_dir)))
    validation_root = config_key_value(config, *VALIDATION_ROOT_KEY)
    if validation_root:
        folders.append((".".join(VALIDATION_ROOT_KEY), _config_path(validation_root, base_dir)))
    for section, key in WEIGHTS_PATH_KEYS:
        value = config_key_value(config, section, key)
        if value:
            path = _config_path(value, base_dir)
            (folders if path.is_dir() else files).append((key if section is None else f"{section}.{key}", path))
    return files, folders


def guard_train(args, config, out_dir, base_dir) -> None:
    """The guard of ``hift train`` once its config is read (before any data or model): the run
    folder ``out_dir`` and ``feature_cache.dir`` against every data folder and file the config
    names, the config file itself and ``--resume``'s checkpoint."""
    files, folders = train_inputs(config, base_dir)
    own, _ = _train_inputs_of_args(args)
    outputs = [("--out", out_dir)]
    if config.feature_cache.dir:
        outputs.append(("feature_cache.dir", _config_path(config.feature_cache.dir, base_dir)))
    _refuse_overwriting_inputs(args, out_dir, files + folders)
    guard(folders=outputs, inputs=own + files, input_folders=folders)


def _prepare(args) -> Dict:
    return dict(folders=[("--out", args.out)], input_folders=[("--root", args.root)])


def _results_folders(results) -> Labelled:
    """The tracker folders ``RESULTS/<dataset>/<tracker>/`` of a results folder being scored."""
    root = Path(str(results))
    if not root.is_dir():
        return []
    return [("results folder", tracker) for dataset in sorted(root.iterdir()) if dataset.is_dir()
            for tracker in sorted(dataset.iterdir()) if tracker.is_dir()]


def _results_datasets(trackers: Labelled) -> Labelled:
    """The dataset folders ``RESULTS/<dataset>/`` above ``trackers``: a folder written there would be
    scored as a tracker by the next ``hift eval``."""
    return [("results folder", folder) for folder in sorted({Path(tracker).parent for _, tracker in trackers})]


def _eval(args) -> Dict:
    """The outputs of ``hift eval``; and, its inputs being results, each tracker folder it scores
    must hold the results of one run (:func:`hift.io.run_records.check_consistent`)."""
    from hift.io.run_records import check_consistent

    trackers = [check_name(name, "--tracker") for name in _arg(args, "trackers") or ()]
    results = _results_folders(args.results)
    for _, folder in results:
        if not trackers or folder.name in trackers:
            # a tracker's name comes from its folder: printed in tables and the terminal, it must be a plain name
            check_name(folder.name, f"the tracker folder in {folder.parent}:")
            check_consistent(folder)
    files = [(f"--{name}", _arg(args, name)) for name in ("json", "markdown", "latex", "html")]
    roots = [("--root", root) for root in args.root]
    return dict(files=files, folders=[("--plots", args.plots)], input_folders=roots + results + _results_datasets(results))


def test_output_folder(args, dataset: str) -> Path:
    """``RESULTS/<dataset>/<name>`` of ``hift test``, the name checked (:func:`check_name`)."""
    name = check_name(args.name, "--name") if args.name is not None else args.tracker
    return Path(args.results) / dataset / name


def guard_test(args, dataset: str) -> Path:
    """The guard of ``hift test`` (the benchmark's name is known once it is read): its output
    folder ``RESULTS/<dataset>/<name>``, checked against the dataset, weights and peer files."""
    out = test_output_folder(args, dataset)
    peer_files, peer_folders = _peer_inputs(args)
    weights = _weights(args) if args.tracker == "hift" else []
    guard(folders=[("--results", out)], inputs=weights + peer_files, input_folders=[("--root", args.root)],
          input_contents=peer_folders + _weights_folder(args))
    return out


COMMANDS = {"track": _track, "demo": _demo, "bench": _bench, "export": _export, "train": _train,
            "prepare": _prepare, "eval": _eval}


def guard_command(command: str, args) -> None:
    """The guard of one command (``hift test``: :func:`guard_test`), from its parsed arguments."""
    guard(**COMMANDS[command](args))

