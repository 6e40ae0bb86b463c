"""Success and precision plots in the style of the HiFT paper (pysot-toolkit's OPE figures).

One PNG and one PDF per plot: square axes with a grid, thick lines, each tracker in the colour of
its place among the report's trackers sorted by name (so the same in every plot of a report; hift
always green, as its box in videos), the legend sorted by score (best first) with the score in
each label (``[0.594] SiamAPN++``: AUC for success, precision at 20 px for precision), the
convention named under the title. matplotlib is imported only here and only when a plot is drawn.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence as Seq, Tuple, Union

import numpy as np


from hift.errors import InputError
from hift.evaluation import conventions as conv
from hift.evaluation.report import Report, report_attributes
from hift.io.atomic import ensure_folder

COLOURS = [(1, 0, 0), (0, 1, 0), (1, 0, 1), (1, 1, 0), (0, 162 / 255, 232 / 255), (0.5, 0.5, 0.5),
           (0, 0, 1), (0, 1, 1), (136 / 255, 0, 21 / 255), (1, 127 / 255, 39 / 255), (0, 0, 0)]
LINE_STYLES = ["-", "--", ":"]
HIFT_NAME = "hift"
HIFT_COLOUR = (0, 1, 0)  # RGB of hift.io.overlay.TRACKER_COLOUR, the box of hift's videos and live view


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise InputError("plots need matplotlib: pip install matplotlib") from None
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def tracker_styles(names: Seq[str]) -> Dict[str, Tuple[tuple, str]]:
    """(colour, line style) per tracker: hift always :data:`HIFT_COLOUR`, solid (in the demo's plots,
    every report and its videos alike); the others by their place among ``names`` sorted, over the
    other colours, so every plot drawn for one report gives a tracker the same colour."""
    others = [c for c in COLOURS if c != HIFT_COLOUR]
    styles, place = {}, 0
    for name in sorted(set(names)):
        if name.lower() == HIFT_NAME:
            styles[name] = (HIFT_COLOUR, LINE_STYLES[0])
            continue
        styles[name] = (others[place % len(others)], LINE_STYLES[(place // len(others)) % len(LINE_STYLES)])
        place += 1
    return styles


def _curve_figure(plt, curves, scores, names, styles, x, title, subtitle, xlabel, ylabel, xlim, legend_loc,
                  size: float = 6.0, font: float = 11):
    order = sorted(range(len(names)), key=lambda i: (-scores[i], names[i]))
    fig, ax = plt.subplots(figsize=(size, size))
    for i in order:
        colour, style = styles[names[i]]
        ax.plot(x, curves[i], color=colour, linestyle=style, linewidth=2 if size >= 5 else 1.5,
                label=f"[{scores[i]:.3f}] {names[i]}")
    ax.grid(True)
    ax.set_xlim(*xlim)
    ax.set_ylim(0, 1)
    ax.set_aspect((xlim[1] - xlim[0]) / 1.0)
    ax.set_xlabel(xlabel, fontsize=font - 1)
    ax.set_ylabel(ylabel, fontsize=font - 1)
    ax.set_title(f"{title}\n{subtitle}", fontweight="bold", fontsize=font)
    ax.legend(loc=legend_loc, labelspacing=0.2, fontsize=font - 2)
    fig.tight_layout()
    return fig


def _save(plt, fig, out_base: Path) -> List[Path]:
    paths = []
    ensure_folder(out_base.parent)
    for suffix in (".png", ".pdf"):
        path = out_base.with_name(out_base.name + suffix)
        fig.savefig(path, dpi=150 if suffix == ".png" else None)
        paths.append(path)
    plt.close(fig)
    return paths


def png_bytes(fig, dpi: int = 100) -> bytes:
    """``fig`` as PNG bytes (for embedding); the figure is closed."""
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    _pyplot().close(fig)
    return buffer.getvalue()


def report_figures(report: Report, attribute: Optional[str] = None, size: float = 6.0, font: float = 11,
                   short_titles: bool = False, palette: Optional[Seq[str]] = None):
    """The success and precision figures of ``report`` (or of one attribute), or [] without trackers;
    ``short_titles`` names only the attribute (for small plots under a caption); ``palette``: the
    tracker names the colours are dealt over (default: the report's), the same for every report of a run."""
    plt = _pyplot()
    styles = tracker_styles(palette or list(report.trackers))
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
    if short_titles and attribute is not None:
        label, subtitle = f"{long_name} ({count})", f"{report.dataset}, convention: {report.convention}"
    success = _curve_figure(
        plt, [s.success_curve for s in scores_of], [s.success_auc for s in scores_of], names, styles,
        conv.SUCCESS_THRESHOLDS_GOT10K if report.convention == "got10k" else conv.SUCCESS_THRESHOLDS,
        label if short_titles else f"Success plots of OPE on {label}", subtitle, "Overlap threshold", "Success rate", (0, 1), "lower left",
        size, font)
    precision = _curve_figure(
        plt, [s.precision_curve for s in scores_of], [s.precision_20 for s in scores_of], names, styles,
        conv.PRECISION_THRESHOLDS, f"Precision plots of OPE on {label}", subtitle,
        "Location error threshold (pixels)", "Precision", (0, 50), "lower right", size, font)
    return [("success", success), ("precision", precision)]


SPEED_PAD = 0.25  # of the spread of the precisions (at least 0.1), kept free above and below the markers
SPEED_FPS_PAD = 1.6  # factor of free FPS range left and right of the markers (log axis)


def padded_range(low: float, high: float, pad: float = SPEED_PAD, minimum_span: float = 0.1) -> Tuple[float, float]:
    """(bottom, top) of an axis holding values from ``low`` to ``high`` off its borders: ``pad`` times
    their spread (at least ``minimum_span``) free on each side, the bottom not below 0."""
    span = max(high - low, minimum_span)
    return max(0.0, low - pad * span), high + pad * span


def speed_figure(report: Report, palette: Optional[Seq[str]] = None):
    """Precision at 20 px against FPS (log scale), one marker per tracker with timings, as in the
    HiFT paper's speed figure; None when no tracker has timings. The markers keep off the borders
    (precisions near 1 included) and each name sits beside its marker, on the side with room.
    ``palette`` as for report_figures."""
    timed = [t for t in report.trackers.values() if t.fps is not None and t.fps > 0]
    if not timed:
        return None
    plt = _pyplot()
    styles = tracker_styles(palette or list(report.trackers))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    slowest, fastest = min(t.fps for t in timed), max(t.fps for t in timed)
    left, right = slowest / SPEED_FPS_PAD, fastest * SPEED_FPS_PAD
    middle = float(np.sqrt(left * right))  # the middle of a log axis
    for t in sorted(timed, key=lambda t: t.name):
        ax.scatter([t.fps], [t.precision_20], s=70, color=styles[t.name][0], edgecolors="black", zorder=3,
                   label=t.name)
        on_left = t.fps > middle
        ax.annotate(t.name, (t.fps, t.precision_20), textcoords="offset points", xytext=(-8 if on_left else 8, 0),
                    ha="right" if on_left else "left", va="center", fontsize=9)
    ax.set_xscale("log")
    ax.set_xlim(left, right)
    ax.grid(True, which="both", alpha=0.4)
    ax.set_xlabel("Tracking speed (FPS, from the _time.txt files; log scale)")
    ax.set_ylabel(conv.MEASURE_NAMES["precision_20"])
    ax.set_title(f"Precision and speed on {report.dataset}\nconvention: {report.convention}", fontweight="bold",
                 fontsize=11)
    bottom, top = padded_range(min(t.precision_20 for t in timed), max(t.precision_20 for t in timed))
    ax.set_ylim(bottom, top)
    ax.set_yticks([tick for tick in ax.get_yticks() if bottom <= tick <= min(top, 1.0)])  # no precision above 1
    ax.set_ylim(bottom, top)
    fig.tight_layout()
    return fig


def plot_report(report: Report, out_dir: Union[str, Path], attribute: Optional[str] = None,
                palette: Optional[Seq[str]] = None) -> List[Path]:
    """Write ``<dataset>[_<attr>]_success`` and ``_precision`` as PNG and PDF; return the paths."""
    plt = _pyplot()
    base = Path(out_dir) / _safe(report.dataset + (f"_{attribute}" if attribute else ""))
    paths: List[Path] = []
    for kind, fig in report_figures(report, attribute, palette=palette):
        paths += _save(plt, fig, base.with_name(f"{base.name}_{kind}"))
    return paths


def plot_all(report: Report, out_dir: Union[str, Path], attributes: bool = False,
             palette: Optional[Seq[str]] = None) -> List[Path]:
    """The overall plots of ``report`` and, with ``attributes``, one pair per attribute (none for the
    conventions without OPE curves: got10k_ao, vot)."""
    if report.convention not in conv.OPE_CONVENTIONS:
        return []
    paths = plot_report(report, out_dir, palette=palette)
    if attributes:
        for attribute in report_attributes(report):
            paths += plot_report(report, out_dir, attribute, palette=palette)
    return paths


def run_palette(reports: Seq[Report]) -> List[str]:
    """Every tracker of ``reports``: one colour per tracker across all their plots."""
    return sorted({name for report in reports for name in report.trackers})
