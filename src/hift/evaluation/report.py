"""Evaluate result folders against a benchmark and format the report.

``evaluate`` scores every tracker found in ``RESULTS/<dataset>/`` (or the ones asked for) on every
sequence of the benchmark, under one convention (:mod:`hift.evaluation.conventions`), also per
attribute. ``mean_report`` averages several datasets' reports per tracker, as the average table of
the HiFT paper does (plain mean of the per-benchmark scores). Every formatter prints the
convention used, since the conventions disagree from the 3rd or 4th decimal on.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence as Seq, Union

import numpy as np

from hift.errors import InputError
from hift.evaluation import conventions as conv
from hift.evaluation.benchmarks import Benchmark
from hift.evaluation.results import find_time_file, fit_to_frames, read_boxes, read_times

CONVENTION_NOTES = {
    "hift": "hift (HiFT's bundled toolkit: success needs GT w,h > 0; GT centre not > 0 counts as a hit; all frames in the denominator)",
    "pysot": "pysot (pysot-toolkit: success needs GT x,y,w,h > 0; GT centre not > 0 counts as a hit; all frames in the denominator)",
    "got10k": "got10k (got10k 0.1.3: first box = GT; UAV123 family drops NaN-GT frames, other datasets mask nothing)",
}


@dataclass
class TrackerScores:
    """One tracker on one dataset (or the mean over datasets)."""

    name: str
    overall: conv.SequenceScores
    fps: Optional[float]
    per_sequence: Dict[str, conv.SequenceScores] = field(default_factory=dict)
    attributes: Dict[str, conv.SequenceScores] = field(default_factory=dict)
    attribute_counts: Dict[str, int] = field(default_factory=dict)
    n_sequences: int = 0

    @property
    def success_auc(self) -> float:
        return self.overall.success_auc

    @property
    def precision_20(self) -> float:
        return self.overall.precision_20

    @property
    def norm_precision_20(self) -> float:
        return self.overall.norm_precision_20


@dataclass
class Report:
    """Scores of several trackers on one dataset (``dataset`` may be ``mean(A, B)``)."""

    dataset: str
    convention: str
    trackers: Dict[str, TrackerScores]
    n_sequences: int
    attribute_names: Dict[str, str] = field(default_factory=dict)
    notes: List[str] = field(default_factory=list)

    def ranked(self, key: str = "success_auc") -> List[TrackerScores]:
        """Trackers sorted by ``key`` (best first), ties by name."""
        return sorted(self.trackers.values(), key=lambda t: (-getattr(t, key), t.name))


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
             convention: str = "hift", progress: bool = False) -> Report:
    """Score ``trackers`` (default: all folders) of ``RESULTS/<dataset>`` on ``benchmark``; with
    ``progress``, a bar over the result files (on standard error)."""
    from tqdm import tqdm

    conv.check_convention(convention)
    folder = dataset_results_dir(results_dir, benchmark.name)
    names = list(trackers) if trackers else list_trackers(results_dir, benchmark.name)
    report = Report(benchmark.name, convention, {}, len(benchmark), dict(benchmark.attribute_names))
    if not benchmark.complete:
        part = (f"{len(benchmark)} TRE runs of a partial {benchmark.dataset}" if benchmark.base
                else f"only {len(benchmark)} sequences of {benchmark.name}")
        report.notes.append(f"{part}: not comparable with the full benchmark")
    bar = tqdm(total=len(names) * len(benchmark), desc=f"scoring {benchmark.name}", unit="result",
               disable=not progress, leave=False, dynamic_ncols=True)
    try:
        for name in names:
            report.trackers[name] = _score_tracker(benchmark, folder / name, name, convention, bar.update)
    finally:
        bar.close()  # before any error line, which would otherwise share the bar's line
    return report


def _score_tracker(benchmark: Benchmark, tracker_dir: Path, name: str, convention: str, on_result) -> TrackerScores:
    """One tracker's scores per sequence, overall and per attribute, from its result folder."""
    if not tracker_dir.is_dir():
        raise InputError(f"{name}: no results folder {tracker_dir}")
    per_sequence: Dict[str, conv.SequenceScores] = {}
    times = []
    for sequence in benchmark:
        path = tracker_dir / f"{sequence.name}.txt"
        if not path.is_file():
            raise InputError(f"{name}: no result for sequence {sequence.name} ({path})")
        boxes = fit_to_frames(read_boxes(path), len(sequence), str(path))
        per_sequence[sequence.name] = conv.score_sequence(
            boxes, sequence.ground_truth, convention, benchmark.dataset, sequence.absent)
        time_file = find_time_file(path)
        if time_file is not None:
            times.append(read_times(time_file))
        on_result(1)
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
        overall = conv.mean_scores([r.trackers[name].overall for r in reports])
        fps_values = [r.trackers[name].fps for r in reports]
        fps = float(np.mean(fps_values)) if all(f is not None for f in fps_values) else None
        report.trackers[name] = TrackerScores(name, overall, fps, n_sequences=sum(r.trackers[name].n_sequences for r in reports))
    return report


# --- formatting ----------------------------------------------------------------------------------

def _fps_text(fps: Optional[float]) -> str:
    return "-" if fps is None else f"{fps:.1f}"


def _rows(report: Report):
    for t in report.ranked():
        yield t.name, f"{t.success_auc:.3f}", f"{t.precision_20:.3f}", f"{t.norm_precision_20:.3f}", _fps_text(t.fps)


HEADER = ("Tracker", "Success AUC", "Precision@20", "Norm.Prec@0.2", "FPS")


def format_terminal(report: Report, attributes: bool = False) -> str:
    """Plain-text table sorted by success AUC, headed by the dataset and the convention."""
    lines = [f"{report.dataset} ({report.n_sequences} sequences) - convention: {CONVENTION_NOTES[report.convention]}"]
    lines += [f"note: {n}" for n in report.notes]
    rows = [HEADER] + list(_rows(report))
    widths = [max(len(r[i]) for r in rows) for i in range(len(HEADER))]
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
    for metric, title in (("success_auc", "Success AUC"), ("precision_20", "Precision@20")):
        lines.append("")
        lines.append(f"{report.dataset} per attribute, {title} (convention: {report.convention})")
        header = ["Tracker"] + [f"{a}({_count(report, a)})" for a in names]
        rows = [header]
        for t in report.ranked():
            rows.append([t.name] + [f"{getattr(t.attributes[a], metric):.3f}" if a in t.attributes else "-" for a in names])
        widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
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
        out.append("| " + " | ".join(HEADER) + " |")
        out.append("|---|" + "---:|" * (len(HEADER) - 1))
        out += ["| " + " | ".join(markdown_escape(cell) for cell in row) + " |" for row in _rows(report)]
        if attributes and report_attributes(report):
            names = report_attributes(report)
            for metric, title in (("success_auc", "Success AUC"), ("precision_20", "Precision@20")):
                out.append(f"\n{markdown_escape(report.dataset)} per attribute, {title}:\n")
                out.append("| Tracker | " + " | ".join(f"{markdown_escape(a)} ({_count(report, a)})" for a in names) + " |")
                out.append("|---|" + "---:|" * len(names))
                for t in report.ranked():
                    out.append(f"| {markdown_escape(t.name)} | " + " | ".join(
                        f"{getattr(t.attributes[a], metric):.3f}" if a in t.attributes else "-" for a in names) + " |")
        out.append("")
    return "\n".join(out)


def _latex_escape(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#"), ("$", r"\$")):
        text = text.replace(a, b)
    return text


def format_latex(reports: Seq[Report]) -> str:
    """A LaTeX ``tabular`` per report (booktabs), the convention in a comment and the caption."""
    out = []
    for report in reports:
        out.append(f"% {report.dataset}: convention {CONVENTION_NOTES[report.convention]}")
        out.append(r"\begin{table}[t]\centering")
        out.append(rf"\caption{{{_latex_escape(report.dataset)}: OPE results ({report.convention} convention).}}")
        out.append(r"\begin{tabular}{lcccc}\toprule")
        out.append(r"Tracker & Success AUC & Precision@20 & Norm.\ precision & FPS \\ \midrule")
        for row in _rows(report):
            out.append(" & ".join(_latex_escape(c) for c in row) + r" \\")
        out.append(r"\bottomrule\end{tabular}\end{table}")
        out.append("")
    return "\n".join(out)


def report_to_dict(report: Report) -> dict:
    """The JSON schema of ``hift eval --json`` for one report."""
    trackers = {}
    for t in report.ranked():
        trackers[t.name] = {
            "success_auc": t.success_auc,
            "precision_20": t.precision_20,
            "norm_precision_20": t.norm_precision_20,
            "fps": t.fps,
            "sequences": t.n_sequences,
            "attributes": {a: {"success_auc": s.success_auc, "precision_20": s.precision_20,
                               "sequences": t.attribute_counts.get(a, 0)} for a, s in t.attributes.items()},
        }
    return {"dataset": report.dataset, "convention": report.convention, "trackers": trackers}


def format_json(reports: Seq[Report], mean: Optional[Report] = None) -> str:
    """One report: its object. Several: ``{"datasets": [...], "mean": {...}}``."""
    if len(reports) == 1 and mean is None:
        data = report_to_dict(reports[0])
    else:
        data = {"datasets": [report_to_dict(r) for r in reports]}
        if mean is not None:
            data["mean"] = report_to_dict(mean)
    return json.dumps(data, indent=2) + "\n"
