"""Success and precision plots in the style of the HiFT paper (pysot-toolkit's OPE figures).

One PNG and one PDF per plot: square axes with a grid, thick lines in a fixed colour cycle, the
legend sorted by score (best first) with the score in each label (``[0.594] SiamAPN++``: AUC for
success, precision at 20 px for precision), the convention named under the title. matplotlib is
imported only here and only when a plot is drawn (it is an optional dependency: ``hift[plots]``).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence as Seq, Union

import numpy as np

from hift.errors import InputError
from hift.evaluation import conventions as conv
from hift.evaluation.report import Report
from hift.io.atomic import ensure_folder

COLOURS = [(1, 0, 0), (0, 1, 0), (1, 0, 1), (1, 1, 0), (0, 162 / 255, 232 / 255), (0.5, 0.5, 0.5),
           (0, 0, 1), (0, 1, 1), (136 / 255, 0, 21 / 255), (1, 127 / 255, 39 / 255), (0, 0, 0)]
LINE_STYLES = ["-", "--", ":"]


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise InputError("plots need matplotlib: pip install 'hift-tracker[plots]'") from None
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _draw(plt, curves, scores, names, x, title, subtitle, xlabel, ylabel, xlim, legend_loc, out_base: Path) -> List[Path]:
    order = sorted(range(len(names)), key=lambda i: (-scores[i], names[i]))
    fig, ax = plt.subplots(figsize=(6, 6))
    for rank, i in enumerate(order):
        ax.plot(x, curves[i], color=COLOURS[rank % len(COLOURS)],
                linestyle=LINE_STYLES[(rank // len(COLOURS)) % len(LINE_STYLES)], linewidth=2,
                label=f"[{scores[i]:.3f}] {names[i]}")
    ax.grid(True)
    ax.set_xlim(*xlim)
    ax.set_ylim(0, 1)
    ax.set_aspect((xlim[1] - xlim[0]) / 1.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(f"{title}\n{subtitle}", fontweight="bold", fontsize=11)
    ax.legend(loc=legend_loc, labelspacing=0.2, fontsize=9)
    fig.tight_layout()
    paths = []
    ensure_folder(out_base.parent)
    for suffix in (".png", ".pdf"):
        path = out_base.with_name(out_base.name + suffix)
        fig.savefig(path, dpi=150 if suffix == ".png" else None)
        paths.append(path)
    plt.close(fig)
    return paths


def plot_report(report: Report, out_dir: Union[str, Path], attribute: Optional[str] = None) -> List[Path]:
    """Write ``<dataset>[_<attr>]_success`` and ``_precision`` as PNG and PDF; return the paths."""
    plt = _pyplot()
    trackers = list(report.trackers.values())
    if attribute is not None:
        trackers = [t for t in trackers if attribute in t.attributes]
        scores_of = [t.attributes[attribute] for t in trackers]
        count = max(t.attribute_counts.get(attribute, 0) for t in trackers) if trackers else 0
        long_name = report.attribute_names.get(attribute, attribute)
        label = f"{report.dataset} - {long_name} ({count})"
    else:
        scores_of = [t.overall for t in trackers]
        label = report.dataset
    if not trackers:
        return []
    names = [t.name for t in trackers]
    subtitle = f"convention: {report.convention}"
    base = Path(out_dir) / _safe(report.dataset + (f"_{attribute}" if attribute else ""))
    paths = _draw(plt, [s.success_curve for s in scores_of], [s.success_auc for s in scores_of], names,
                  conv.SUCCESS_THRESHOLDS_GOT10K if report.convention == "got10k" else conv.SUCCESS_THRESHOLDS,
                  f"Success plots of OPE on {label}", subtitle, "Overlap threshold", "Success rate",
                  (0, 1), "lower left", base.with_name(base.name + "_success"))
    paths += _draw(plt, [s.precision_curve for s in scores_of], [s.precision_20 for s in scores_of], names,
                   conv.PRECISION_THRESHOLDS, f"Precision plots of OPE on {label}", subtitle,
                   "Location error threshold (pixels)", "Precision", (0, 50), "lower right",
                   base.with_name(base.name + "_precision"))
    return paths


def plot_all(report: Report, out_dir: Union[str, Path], attributes: bool = False) -> List[Path]:
    """The overall plots of ``report`` and, with ``attributes``, one pair per attribute."""
    paths = plot_report(report, out_dir)
    if attributes:
        names = []
        for t in report.trackers.values():
            names += [a for a in t.attributes if a not in names]
        for attribute in names:
            paths += plot_report(report, out_dir, attribute)
    return paths
