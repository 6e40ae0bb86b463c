"""Evaluate result folders against a benchmark and format the report.

``evaluate`` scores every tracker found in ``RESULTS/<dataset>/`` (or the ones asked for) on every
sequence of the benchmark, under one convention (:mod:`hift.evaluation.conventions`), also per
attribute. ``mean_report`` averages several datasets' reports per tracker, as the average table of
the HiFT paper does (plain mean of the per-benchmark scores). Every formatter prints the
convention used, since the conventions disagree from the 3rd or 4th decimal on.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Dict, List, Optional, Sequence as Seq, Tuple, Union

import numpy as np

from hift.errors import InputError
from hift.evaluation import conventions as conv
from hift.evaluation.benchmarks import Benchmark
from hift.evaluation.oracle import apply_oracle, check_oracle, oracle_name
from hift.evaluation.report_data import Report, TrackerScores  # noqa: F401 (re-exported)
from hift.evaluation.results import (
    ResultWarning, find_time_file, fit_to_frames, read_boxes, some_names, time_path, usable_times, warn_untimed,
)

CONVENTION_NOTES = {
    "hift": "hift (HiFT's bundled toolkit: success needs GT w,h > 0; GT centre not > 0 counts as a hit; all frames in the denominator)",
    "pysot": "pysot (pysot-toolkit: success needs GT x,y,w,h > 0; GT centre not > 0 counts as a hit; all frames in the denominator)",
    "got10k": "got10k (got10k 0.1.3: first box = GT; UAV123 family drops NaN-GT frames, other datasets mask nothing)",
    "pytracking": "pytracking (pytracking's extract_results: first box = GT; valid frames need GT x,y,w,h > 0; invalid frames "
                  "fail success, pass normalized precision, pass precision on UAV123 datasets and fail it elsewhere; "
                  "all frames in the denominator)",
    "got10k_ao": "got10k_ao (got10k 0.1.3 ExperimentGOT10k: frame 1 left out, only frames with the target visible, "
                 "boxes clipped to the image; AO and SR pooled over all frames of all sequences)",
    "vot": "vot (vot-toolkit supervised experiment: re-initialised 5 frames after a zero-overlap failure; accuracy "
           "leaves out 10 frames after each initialisation; EAO over the dataset's sequence-length interval)",
}


def dataset_results_dir(results_dir: Union[str, Path], dataset: str) -> Path:
    """``RESULTS/<dataset>``, or RESULTS itself when it is already named after the dataset."""
    results_dir = Path(results_dir)
    if (results_dir / dataset).is_dir():
        return results_dir / dataset
    if results_dir.name == dataset and results_dir.is_dir():
        return results_dir
    raise InputError(f"{dataset}: no results folder {results_dir / dataset} (expected RESULTS/{dataset}/<tracker>/<seq>.txt)")


def list_trackers(results_dir: Union[str, Path], dataset: str) -> List[str]:
    """Tracker folders under ``RESULTS/<dataset>``."""
    folder = dataset_results_dir(results_dir, dataset)
    names = sorted(p.name for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not names:
        raise InputError(f"{folder}: no tracker folders (expected {folder}/<tracker>/<seq>.txt)")
    return names


def evaluate(benchmark: Benchmark, results_dir: Union[str, Path], trackers: Optional[Seq[str]] = None,
             convention: str = "hift", progress: bool = False, eao_interval: Optional[Seq[int]] = None,
             oracles: Seq[str] = ()) -> Report:
    """Score ``trackers`` (default: all folders) of ``RESULTS/<dataset>`` on ``benchmark``; with
    ``progress``, a bar over the result files (on standard error). ``eao_interval`` (low, high) is
    the sequence-length interval of EAO under ``vot`` (default VOT2018's). Each of ``oracles``
    (:data:`hift.evaluation.oracle.ORACLES`, one-pass conventions only) adds a row
    ``NAME+oracle`` per tracker: its boxes with the ground truth's size or centre, no speed."""
    from tqdm import tqdm

    conv.check_convention(convention, conv.ALL_CONVENTIONS)
    for oracle in oracles:
        check_oracle(oracle)
    if oracles and convention not in conv.OPE_CONVENTIONS:
        raise InputError(f"oracle rows ({', '.join(oracles)}) are defined for one-pass conventions "
                         f"({', '.join(conv.OPE_CONVENTIONS)}), not {convention}")
    folder = dataset_results_dir(results_dir, benchmark.name)
    names = list(trackers) if trackers else list_trackers(results_dir, benchmark.name)
    if convention == "got10k_ao":
        from hift.evaluation.got10k_metrics import evaluate_ao

        return evaluate_ao(benchmark, folder, names)
    if convention == "vot":
        from hift.evaluation.vot import EAO_INTERVAL, evaluate_vot

        return evaluate_vot(benchmark, folder, names, tuple(eao_interval or EAO_INTERVAL))
    report = Report(benchmark.name, convention, {}, len(benchmark), dict(benchmark.attribute_names))
    if not benchmark.complete:
        part = (f"{len(benchmark)} TRE runs of a partial {benchmark.dataset}" if benchmark.base
                else f"only {len(benchmark)} sequences of {benchmark.name}")
        report.notes.append(f"{part}: not comparable with the full benchmark")
    bar = tqdm(total=len(names) * len(benchmark) * (1 + len(oracles)), desc=f"scoring {benchmark.name}",
               unit="result", disable=not progress, leave=False, dynamic_ncols=True)
    try:
        for name in names:
            report.trackers[name] = _score_tracker(benchmark, folder / name, name, convention, bar.update)
            for oracle in oracles:
                row = oracle_name(name, oracle)
                report.trackers[row] = _score_tracker(benchmark, folder / name, row, convention, bar.update, oracle)
    finally:
        bar.close()  # before any error line, which would otherwise share the bar's line
    return report


def _score_tracker(benchmark: Benchmark, tracker_dir: Path, name: str, convention: str, on_result,
                  oracle: Optional[str] = None) -> TrackerScores:
    """One tracker's scores per sequence, overall and per attribute, from its result folder (its
    boxes under ``oracle`` where given, with no speed: the oracle is not what the tracker ran)."""
    if not tracker_dir.is_dir():
        raise InputError(f"{name}: no results folder {tracker_dir}")
    per_sequence: Dict[str, conv.SequenceScores] = {}
    times, untimed = [], []
    results = _result_files(tracker_dir, benchmark, name)
    for sequence in benchmark:
        path = results.get(sequence.name.casefold(), tracker_dir / f"{sequence.name}.txt")
        if not path.is_file():
            raise InputError(f"{name}: no result for sequence {sequence.name} ({path})")
        per_sequence[sequence.name], boxes = _score_file(path, sequence, convention, benchmark.dataset, oracle)
        time_file = None if oracle else find_time_file(path)
        if time_file is not None:
            seconds = usable_times(time_file, boxes)
            if seconds is not None:
                times.append(seconds)
        elif not oracle:
            untimed.append(path)
        on_result(1)
    warn_untimed(untimed, len(per_sequence), lambda path: time_path(path).name)
    attributes: Dict[str, conv.SequenceScores] = {}
    counts: Dict[str, int] = {}
    for attribute in _attribute_order(benchmark):
        members = [per_sequence[s.name] for s in benchmark if attribute in s.attributes]
        if members:
            attributes[attribute] = conv.mean_scores(members)
            counts[attribute] = len(members)
    return TrackerScores(name, conv.mean_scores(per_sequence.values()),
                         conv.mean_fps(times, convention) if times else None,
                         per_sequence, attributes, counts, len(per_sequence))


def _result_files(tracker_dir: Path, benchmark: Benchmark, name: str) -> Dict[str, Path]:
    """The result files ``<seq>.txt`` of a tracker folder by their sequence name, matched ignoring
    case (another toolkit may write ``gull2.txt`` for DTB70's Gull2; two spellings of one name are
    an InputError). Where the benchmark is complete, files that match none of its sequences are
    named in a warning: results of another dataset, or of sequences renamed since, are not scored."""
    found: Dict[str, Path] = {}
    for path in sorted(tracker_dir.glob("*.txt")):
        if path.stem.endswith("_time") or path.name.startswith("."):
            continue
        key = path.stem.casefold()
        if key in found and found[key].name != path.name:
            raise InputError(f"{name}: {found[key].name} and {path.name} in {tracker_dir} are results of one "
                             "sequence; keep one of them")
        found[key] = path
    known = {sequence.name.casefold() for sequence in benchmark}
    unmatched = sorted(p.name for key, p in found.items() if key not in known)
    if benchmark.complete and unmatched:
        warnings.warn(ResultWarning(f"{tracker_dir}: {len(unmatched)} result file(s) of no {benchmark.dataset} "
                                    f"sequence, not scored: {some_names(unmatched)}"))
    return found


def _score_file(path: Path, sequence, convention: str, dataset: str,
                oracle: Optional[str] = None) -> Tuple[conv.SequenceScores, int]:
    """One result file scored under an OPE convention (its boxes under ``oracle`` where given),
    and the number of boxes the file holds. pytracking sees the file as written (its own length
    and validity rules) and the annotation file as written (absent frames not blanked)."""
    if convention != "pytracking":
        written = read_boxes(path)
        boxes = fit_to_frames(written, len(sequence), str(path))
        if oracle:
            boxes = apply_oracle(oracle, boxes, sequence.ground_truth)
        return conv.score_sequence(boxes, sequence.ground_truth, convention, dataset, sequence.absent), len(written)
    from hift.evaluation import pytracking

    gt = sequence.ground_truth
    if sequence.absent is not None and sequence.annotation_path is not None:
        gt = read_boxes(sequence.annotation_path, warn_nan=False)
    visible = None if sequence.absent is None else ~sequence.absent
    boxes = read_boxes(path, warn_nan=False)
    written = len(boxes)
    if oracle:
        boxes = apply_oracle(oracle, boxes, gt)
    return pytracking.score_sequence(boxes, gt, pytracking.rule_for(dataset), visible, source=str(path)), written


def _attribute_order(benchmark: Benchmark) -> List[str]:
    order = list(benchmark.attribute_names)
    for sequence in benchmark:
        for attribute in sequence.attributes:
            if attribute not in order:
                order.append(attribute)
    return order


def mean_report(reports: Seq[Report]) -> Report:
    """Per tracker, the plain mean of the scores (and curves) over datasets; trackers must be in all."""
    if not reports:
        raise InputError("no reports to average")
    conventions = {r.convention for r in reports}
    if len(conventions) != 1:
        raise InputError("cannot average reports made under different conventions")
    common = [n for n in reports[0].trackers if all(n in r.trackers for r in reports)]
    dataset = "mean(" + ", ".join(r.dataset for r in reports) + ")"
    report = Report(dataset, reports[0].convention, {}, sum(r.n_sequences for r in reports))
    left_out = sorted({n for r in reports for n in r.trackers} - set(common))
    if left_out:
        report.notes.append("left out (not in every dataset): " + ", ".join(left_out))
    for name in common:
        scores = [r.trackers[name] for r in reports]
        overall = conv.mean_scores([t.overall for t in scores]) if all(t.overall is not None for t in scores) else None
        fps_values = [t.fps for t in scores]
        fps = float(np.mean(fps_values)) if all(f is not None for f in fps_values) else None
        values = {k: float(np.mean([t.values[k] for t in scores])) for k in scores[0].values}
        report.trackers[name] = TrackerScores(name, overall, fps, n_sequences=sum(t.n_sequences for t in scores),
                                              values=values)
    return report


# --- formatting ----------------------------------------------------------------------------------

def format_value(key: str, value: Optional[float]) -> str:
    """A measure as every table prints it: 3 decimals, FPS and failure counts 1; ``-`` when unknown."""
    if value is None or not np.isfinite(value):
        return "-"
    return f"{value:.1f}" if key in ("fps", "failures") else f"{value:.3f}"


def header(report: Report) -> tuple:
    """Column names of a report's table: the tracker, then each measure's display name."""
    return ("Tracker",) + tuple(conv.MEASURE_NAMES[m] for m in report.measures)


def _rows(report: Report):
    for t in report.ranked():
        yield (t.name,) + tuple(format_value(m, t.value(m)) for m in report.measures)


#: The columns of an OPE report (``header`` gives those of any report).
HEADER = ("Tracker",) + tuple(conv.MEASURE_NAMES[m] for m in conv.CONVENTION_MEASURES["hift"])
#: Measures of the per-attribute tables.
ATTRIBUTE_MEASURES = ("success_auc", "precision_20")


def title_line(report: Report) -> str:
    """The line above every table: dataset, sequence count and the convention with its rules."""
    return f"{report.dataset} ({report.n_sequences} sequences) - convention: {CONVENTION_NOTES[report.convention]}"


def format_terminal(report: Report, attributes: bool = False) -> str:
    """Plain-text table sorted by the convention's first measure, headed by the dataset and the convention."""
    lines = [title_line(report)]
    lines += [f"note: {n}" for n in report.notes]
    rows = [header(report)] + list(_rows(report))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for k, row in enumerate(rows):
        lines.append("  ".join(c.ljust(widths[0]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(row)))
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    if attributes:
        lines += _attribute_lines(report)
    return "\n".join(lines)


def _attribute_lines(report: Report) -> List[str]:
    names = [a for a in report_attributes(report)]
    if not names:
        return [f"(no attributes known for {report.dataset})"]
    lines = []
    for metric in ATTRIBUTE_MEASURES:
        lines.append("")
        lines.append(f"{report.dataset} per attribute, {conv.MEASURE_NAMES[metric]} (convention: {report.convention})")
        header_row = ["Tracker"] + [f"{a}({_count(report, a)})" for a in names]
        rows = [header_row]
        for t in report.ranked():
            rows.append([t.name] + [f"{getattr(t.attributes[a], metric):.3f}" if a in t.attributes else "-" for a in names])
        widths = [max(len(r[i]) for r in rows) for i in range(len(header_row))]
        for row in rows:
            lines.append("  ".join(c.ljust(widths[0]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(row)))
    return lines


def report_attributes(report: Report) -> List[str]:
    """The attributes that some tracker of ``report`` has scores for, in the dataset's order."""
    order = list(report.attribute_names)
    for t in report.trackers.values():
        for a in t.attributes:
            if a not in order:
                order.append(a)
    return [a for a in order if any(a in t.attributes for t in report.trackers.values())]


def _count(report: Report, attribute: str) -> int:
    return max((t.attribute_counts.get(attribute, 0) for t in report.trackers.values()), default=0)


# HTML's characters (Markdown passes HTML through) as entities; Markdown's own that could make a
# link, code, emphasis or a new table cell, backslash-escaped
_MARKDOWN_SPECIAL = {"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "\\": "\\\\", "|": "\\|",
                     "`": "\\`", "*": "\\*", "[": "\\[", "]": "\\]"}


def markdown_escape(text: str) -> str:
    """``text`` safe in a Markdown table cell or heading: a tracker named ``<svg onload=...>`` shows
    as text, a ``|`` does not start a cell, a line break becomes a space."""
    text = " ".join(str(text).split())
    return "".join(_MARKDOWN_SPECIAL.get(ch, ch) for ch in text)


def format_markdown(reports: Seq[Report], attributes: bool = False) -> str:
    """Markdown tables (one per report), each headed by the dataset and the convention; every name
    from the results (trackers, dataset, attributes, notes) escaped (:func:`markdown_escape`)."""
    out = []
    for report in reports:
        out.append(f"### {markdown_escape(report.dataset)} ({report.n_sequences} sequences)\n")
        out.append(f"Convention: {CONVENTION_NOTES[report.convention]}\n")
        out += [f"Note: {markdown_escape(n)}\n" for n in report.notes]
        out.append("| " + " | ".join(header(report)) + " |")
        out.append("|---|" + "---:|" * len(report.measures))
        out += ["| " + " | ".join(markdown_escape(cell) for cell in row) + " |" for row in _rows(report)]
        if attributes and report_attributes(report):
            names = report_attributes(report)
            for metric in ATTRIBUTE_MEASURES:
                out.append(f"\n{markdown_escape(report.dataset)} per attribute, {conv.MEASURE_NAMES[metric]} "
                           f"(convention: {report.convention}):\n")
                out.append("| Tracker | " + " | ".join(f"{markdown_escape(a)} ({_count(report, a)})" for a in names) + " |")
                out.append("|---|" + "---:|" * len(names))
                for t in report.ranked():
                    out.append(f"| {markdown_escape(t.name)} | " + " | ".join(
                        f"{getattr(t.attributes[a], metric):.3f}" if a in t.attributes else "-" for a in names) + " |")
        out.append("")
    return "\n".join(out)


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#", "$": r"\$",
                  "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def _latex_escape(text: str) -> str:
    """``text`` as LaTeX prints it: each special character escaped once (a tracker named ``a}b``
    or ``x^2`` compiles)."""
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in str(text))


def format_latex(reports: Seq[Report]) -> str:
    """A LaTeX ``tabular`` per report (booktabs), the convention in a comment and the caption."""
    out = []
    for report in reports:
        protocol = "VOT reset-based" if report.convention == "vot" else "OPE"
        out.append(f"% {report.dataset}: convention {CONVENTION_NOTES[report.convention]}")
        out.append(r"\begin{table}[t]\centering")
        out.append(rf"\caption{{{_latex_escape(report.dataset)}: {protocol} results "
                   rf"({_latex_escape(report.convention)} convention).}}")
        out.append(r"\begin{tabular}{l" + "c" * len(report.measures) + r"}\toprule")
        out.append(" & ".join(_latex_escape(c) for c in header(report)) + r" \\ \midrule")
        for row in _rows(report):
            out.append(" & ".join(_latex_escape(c) for c in row) + r" \\")
        out.append(r"\bottomrule\end{tabular}\end{table}")
        out.append("")
    return "\n".join(out)


def _json_number(value: Optional[float]) -> Optional[float]:
    """A measure for JSON: None (``null``) where it is unknown or undefined (NaN is not JSON)."""
    return None if value is None or not np.isfinite(value) else value


def report_to_dict(report: Report) -> dict:
    """The JSON schema of ``hift eval --json`` for one report: per tracker one key per measure of
    the convention (``measures`` maps each key to its display name), with ``convention`` beside."""
    trackers = {}
    for t in report.ranked():
        entry = {m: _json_number(t.value(m)) for m in report.measures}
        entry["sequences"] = t.n_sequences
        if report.convention in conv.OPE_CONVENTIONS:
            entry["attributes"] = {a: {"success_auc": s.success_auc, "precision_20": s.precision_20,
                                       "sequences": t.attribute_counts.get(a, 0)} for a, s in t.attributes.items()}
        if report.convention == "got10k_ao" and t.overall is not None:
            entry["success_curve"] = [float(v) for v in t.overall.success_curve]
        trackers[t.name] = entry
    return {"dataset": report.dataset, "convention": report.convention,
            "convention_note": CONVENTION_NOTES[report.convention],
            "measures": {m: conv.MEASURE_NAMES[m] for m in report.measures}, "trackers": trackers}


def format_json(reports: Seq[Report], mean: Optional[Report] = None) -> str:
    """One report: its object. Several: ``{"datasets": [...], "mean": {...}}``."""
    if len(reports) == 1 and mean is None:
        data = report_to_dict(reports[0])
    else:
        data = {"datasets": [report_to_dict(r) for r in reports]}
        if mean is not None:
            data["mean"] = report_to_dict(mean)
    return json.dumps(data, indent=2) + "\n"
