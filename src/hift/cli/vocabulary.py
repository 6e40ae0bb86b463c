"""One vocabulary of flags across hift's commands: a flag means the same thing in every command
that takes it, lists are comma-separated (``A,B``), and an old spelling stays for one release as a
hidden alias that prints one warning line.

:data:`MEANINGS` says what each flag is; :func:`flag_table` builds the table at the end of
``hift --help`` from the parsers themselves (each flag, its value, the commands taking it), and
tests/test_newcomer_flags.py checks every command against it.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List, Sequence, Tuple

MEANINGS: Dict[str, str] = {
    "--attributes": "also per-attribute results",
    "--backbone": "the backbone of a model built without --weights",
    "--boxes": "box file: one x,y,w,h line per frame ('-': standard output)",
    "--backend": "how the network runs: auto (the fastest measured here), fused, eager, onnxruntime, openvino, int8 or tensorrt",
    "--calibration-data": "data root with train/sequences for int8 calibration",
    "--calibration-frames": "number of int8 calibration crops",
    "--compare": "other backends (A,B) timed in the same run",
    "--config": "training preset or YAML file",
    "--convention": "scoring convention: hift, pysot, got10k, pytracking, got10k_ao or vot",
    "--eao-interval": "vot: the sequence lengths over which EAO is averaged (LOW,HIGH)",
    "--dataset": "benchmark or raw dataset name",
    "--device": "auto, cpu or cuda",
    "--dry-run": "print what would run, run nothing",
    "--format": "export format",
    "--frames": "updates per timed run",
    "--half": "store float16 weights",
    "--html": "self-contained HTML report file",
    "--init": "first box, 0-based pixels",
    "--instance-size": "side of the cached crops",
    "--int8": "also the int8 search graph",
    "--json": "JSON output file",
    "--latex": "LaTeX tables file",
    "--limit": "only the first N items (a quick check)",
    "--markdown": "Markdown tables file",
    "--max-steps": "stop after this many training steps",
    "--name": "folder name of this run under RESULTS/<dataset>/ (several trackers: NAME-<tracker>)",
    "--nano-backbone": "NanoTrack v2 backbone ONNX file",
    "--nano-dir": "folder of the NanoTrack v2 ONNX files",
    "--nano-head": "NanoTrack v2 neck/head ONNX file",
    "--nano3-backend": "how NanoTrack v3 runs: torch or onnxruntime",
    "--nano3-dir": "folder of the NanoTrack v3 weights",
    "--oracle": "also score each tracker with the ground truth's size and with its centre",
    "--out": "output folder",
    "--overlay": "what videos and the window draw: none, box or score",
    "--overwrite": "start anew in a folder that holds a run",
    "--param": "a tracker parameter NAME=VALUE (may repeat)",
    "--plots": "folder for success and precision plots",
    "--published": "the published tracker (no additions)",
    "--quality": "JPEG quality",
    "--quiet": "no progress bars",
    "--repeats": "timed runs",
    "--results": "results folder RESULTS/<dataset>/<tracker>/<seq>.txt",
    "--resume": "continue where a run stopped",
    "--root": "dataset folder",
    "--save-video": "annotated video file",
    "--segments": "K runs per sequence (OTB's TRE)",
    "--protocol": "ope (one pass) or vot (re-initialised after each failure)",
    "--sequences": "only these sequences, A,B (may repeat)",
    "--set": "a config value KEY=VALUE (may repeat)",
    "--shard": "the K-th of N shares of the sequences",
    "--show": "live window (the gui extra)",
    "--skip-bad-frames": "repeat the last box for frames that do not decode",
    "--source": "video file or folder of frames",
    "--splits": "dataset splits, A,B",
    "--threads": "CPU threads",
    "--tracker": "trackers, A,B (test: a folder each; bench: timed in one run; eval: scored)",
    "--vit-dir": "folder (or file) of the VitTrack ONNX model",
    "--weights": "checkpoint (default: the shipped model)",
    "--workers": "processes",
}
DIFFERENCES: Dict[str, str] = {  # flags whose value differs between commands, and why
    "--resume": "train may name the checkpoint to resume from",
}
UNLISTED = ("-h", "--help", "--debug")  # argparse's own and the global --debug: in every command
ONE_RELEASE = "goes in the next release"


def warn(text: str) -> None:
    """One line on standard error, ``hift: deprecated: ...`` (apart from the ``hift: warning:``
    lines about the data, which scripts count)."""
    print(f"hift: deprecated: {text}", file=sys.stderr)


def split_list(values: Sequence[str]) -> List[str]:
    """``["a,b", "c"]`` -> ``["a", "b", "c"]``: comma-separated items, blanks dropped."""
    return [item.strip() for value in values for item in str(value).split(",") if item.strip()]


class ItemChoices(tuple):
    """The choices of a :class:`CommaList`: they iterate as the items one may name (help texts,
    tests), while argparse's own check of a whole value ``A,B`` lets every value through, since
    :class:`CommaList` checks each item and names the one that is not a choice."""

    def __contains__(self, value) -> bool:
        return True


class CommaList(argparse.Action):
    """A list flag, ``--flag A,B`` (repeats add up); the older space-separated ``--flag A B``
    still works with one warning line. ``choices`` are checked per item."""

    def __init__(self, option_strings, dest, nargs=None, choices=None, **kwargs):
        super().__init__(option_strings, dest, nargs="+", **kwargs)
        self.item_choices = tuple(choices) if choices else None
        self.choices = ItemChoices(choices) if choices else None

    def __call__(self, parser, namespace, values, option_string=None):
        if len(values) > 1:
            warn(f"{option_string} {' '.join(values)}: space-separated lists {ONE_RELEASE}; "
                 f"write {option_string} {','.join(values)}")
        items = split_list(values)
        unknown = [item for item in items if self.item_choices and item not in self.item_choices]
        if unknown:
            parser.error(f"argument {option_string}: invalid choice: {unknown[0]!r} "
                         f"(choose from {', '.join(self.item_choices)})")
        setattr(namespace, self.dest, list(getattr(namespace, self.dest, None) or []) + items)


def deprecated(replacement: str, action=None):
    """An action class for an old spelling of ``replacement``: one warning line, then what
    ``action`` (an argparse action class, default: store) does. Give it ``help=argparse.SUPPRESS``."""
    base = action or argparse._StoreAction

    class Deprecated(base):
        replaces = replacement

        def __call__(self, parser, namespace, values, option_string=None):
            warn(f"{option_string} {ONE_RELEASE}: use {replacement}")
            if issubclass(base, CommaList):  # the old spelling's spaces: this one warning says it all
                values = [",".join(values)]
            super().__call__(parser, namespace, values, option_string)

    return Deprecated


def is_folder_spelling(path: str) -> bool:
    """Whether an output path names a folder: an existing folder, or one written with a trailing
    separator (``runs/``)."""
    return os.path.isdir(path) or path.endswith(("/", os.sep))


def folder_or_old_file(file_dest: str, replacement: str, old_form: str = "FILE"):
    """An action class for ``--out DIR`` in a command where ``--out`` named a file before: a
    folder (:func:`is_folder_spelling`) is the output folder; anything else is the old spelling
    of ``replacement`` (one warning line) and goes to ``file_dest``."""

    class FolderOrOldFile(argparse._StoreAction):
        old_spelling = (old_form, replacement)

        def __call__(self, parser, namespace, values, option_string=None):
            if is_folder_spelling(values):
                setattr(namespace, self.dest, values)
                return
            warn(f"{option_string} {old_form} (not an existing folder: {values}) {ONE_RELEASE}: use "
                 f"{replacement} {old_form}; {option_string} is the output folder (an existing one, or DIR/)")
            setattr(namespace, file_dest, values)

    return FolderOrOldFile


def deprecated_flag(replacement: str):
    """:func:`deprecated` for a flag without a value (``store_true``)."""
    return deprecated(replacement, argparse._StoreTrueAction)


def value_form(action: argparse.Action) -> str:
    """What follows the flag in the usage line (``""`` for a flag without a value)."""
    if action.nargs == 0:
        return ""
    if action.metavar is not None:
        return str(action.metavar)
    if action.choices:
        return "{" + ",".join(map(str, action.choices)) + "}"
    return action.dest.upper()


def command_parsers(parser: argparse.ArgumentParser) -> Dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def flag_uses(parser: argparse.ArgumentParser) -> Dict[str, List[Tuple[str, argparse.Action]]]:
    """{flag: [(command, action), ...]} of every option of every command, hidden aliases included."""
    uses: Dict[str, List[Tuple[str, argparse.Action]]] = {}
    for command, sub in command_parsers(parser).items():
        for action in sub._actions:
            for flag in action.option_strings:
                if flag not in UNLISTED:
                    uses.setdefault(flag, []).append((command, action))
    return uses


def _value_column(uses: List[Tuple[str, argparse.Action]]) -> str:
    forms: Dict[str, List[str]] = {}
    for command, action in uses:
        forms.setdefault(value_form(action), []).append(command)
    if len(forms) == 1:
        return next(iter(forms))
    return "; ".join(f"{form or '(none)'} ({', '.join(commands)})" for form, commands in forms.items())


def flag_table(parser: argparse.ArgumentParser) -> str:
    """The flags of every command as a table: flag, value, meaning, commands; then the old
    spellings that still work (with a warning) and what replaces them."""
    rows, old = [], []
    for flag, uses in sorted(flag_uses(parser).items()):
        old += [f"{flag} {action.old_spelling[0]} -> {action.old_spelling[1]} ({command})"
                for command, action in uses if hasattr(action, "old_spelling")]
        replaces = getattr(uses[0][1], "replaces", None)
        if replaces is not None or uses[0][1].help == argparse.SUPPRESS:
            old.append(f"{flag} -> {replaces or '(hidden)'} ({', '.join(command for command, _ in uses)})")
            continue
        rows.append((flag, _value_column(uses), MEANINGS.get(flag, ""), ", ".join(command for command, _ in uses)))
    width = max(len(f"{flag} {value}") for flag, value, _, _ in rows) if rows else 0
    lines = ["flags (the same flag means the same thing in every command; lists are comma-separated, A,B):"]
    for flag, value, meaning, commands in rows:
        lines.append(f"  {f'{flag} {value}'.strip():<{min(width, 28)}}  {meaning} [{commands}]")
    lines += ["where a value differs between commands:"] + [f"  {flag}: {why}" for flag, why in DIFFERENCES.items()]
    if old:
        lines.append("old spellings (they work, with a warning, for one release): " + "; ".join(old))
    return "\n".join(lines)
