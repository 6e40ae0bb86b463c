"""``hift eval --html``: one self-contained HTML page of a report (plots embedded, no network).

The page is rendered from the Jinja2 template ``templates/report.html.j2``: per dataset, the
convention, the success and precision plots, a sortable table of the trackers, the per-attribute
plots and a tracker-by-attribute table where the dataset has attributes, a per-sequence table
(worst sequence first, with a thumbnail of its first frame and box where the frames are present)
and a precision-speed chart from the ``_time.txt`` files. Every number shown carries the exact
value of ``hift eval --json`` in its ``data-value`` attribute, which the sorting uses.
"""

from __future__ import annotations

import base64
from pathlib import Path
from typing import List, Optional, Sequence as Seq, Tuple, Union

import numpy as np

from hift.errors import InputError
from hift.evaluation.benchmarks import Benchmark
from hift.evaluation.conventions import MEASURE_NAMES, OPE_CONVENTIONS
from hift.evaluation.report import CONVENTION_NOTES, Report, report_attributes

THUMBNAIL_WIDTH = 160


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def _figure_uri(fig, dpi: int = 100) -> str:
    from hift.evaluation.plots import png_bytes

    return _data_uri(png_bytes(fig, dpi), "image/png")


def _cell(value: Optional[float], decimals: int = 3) -> dict:
    """A table cell: the text shown and the exact value (``repr``) that sorting and tests read."""
    if value is None or not np.isfinite(value):
        return {"text": "-", "value": ""}
    return {"text": f"{value:.{decimals}f}", "value": repr(float(value))}


def thumbnail(frame_path: Path, box, width: int = THUMBNAIL_WIDTH) -> Optional[str]:
    """The first frame scaled to ``width`` px with its ground-truth box, as a JPEG data URI
    (None when the frame does not decode)."""
    import cv2

    from hift.io.frames import read_image

    try:
        image = read_image(frame_path)
    except InputError:
        return None
    scale = width / image.shape[1]
    small = cv2.resize(image, (width, max(1, round(image.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    if box is not None and np.all(np.isfinite(box)):
        x, y, w, h = (float(v) * scale for v in box)
        cv2.rectangle(small, (round(x), round(y)), (round(x + w), round(y + h)), (0, 255, 0), 2)
    ok, encoded = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return _data_uri(encoded.tobytes(), "image/jpeg") if ok else None


def _section(index: int, report: Report, benchmark: Optional[Benchmark], palette: List[str]) -> dict:
    from hift.evaluation.plots import report_figures, speed_figure, tracker_styles

    ranked = report.ranked()
    ope = report.convention in OPE_CONVENTIONS  # curves and plots exist only for OPE conventions
    styles = tracker_styles(palette)
    colour = {n: "#%02x%02x%02x" % tuple(round(255 * c) for c in styles[n][0]) for n in report.trackers}
    section = {
        "id": f"d{index}", "dataset": report.dataset, "n_sequences": report.n_sequences,
        "convention": report.convention, "convention_note": CONVENTION_NOTES[report.convention],
        "notes": list(report.notes),
        "plots": [_figure_uri(fig) for _, fig in report_figures(report, palette=palette)] if ope else [],
        "trackers": [{"name": t.name, "colour": colour[t.name], "sequences": t.n_sequences,
                      "cells": [_cell(t.value(m), 1 if m in ("fps", "failures") else 3) for m in report.measures]}
                     for t in ranked],
        "metric_names": [MEASURE_NAMES[m] for m in report.measures],
        "attribute_metrics": [(m, MEASURE_NAMES[m]) for m in ("success_auc", "precision_20")],
    }
    speed = speed_figure(report, palette) if ope else None
    section["speed_plot"] = _figure_uri(speed) if speed is not None else None
    section["untimed"] = [t.name for t in ranked if t.fps is None]
    attributes = report_attributes(report)
    section["attributes"] = [{
        "code": a, "name": report.attribute_names.get(a, a),
        "count": max(t.attribute_counts.get(a, 0) for t in report.trackers.values()),
        "plot": _attribute_plot(report, a, palette),
    } for a in attributes]
    section["attribute_rows"] = [{
        "name": t.name, "colour": colour[t.name],
        "cells": {m: [_cell(getattr(t.attributes[a], m)) if a in t.attributes else _cell(None) for a in attributes]
                  for m in ("success_auc", "precision_20")},
    } for t in ranked]
    section["sequences"] = _sequence_rows(report, benchmark, [t.name for t in ranked])
    section["sequence_trackers"] = [t.name for t in ranked] if section["sequences"] else []
    section["thumbnails"] = any(r["thumbnail"] for r in section["sequences"])
    section["sequence_attributes"] = any(r["attributes"] for r in section["sequences"])
    return section


def _attribute_plot(report: Report, attribute: str, palette: List[str]) -> str:
    """The small success plot of one attribute (its precision plot is left out: the table has P@20)."""
    import matplotlib.pyplot as plt

    from hift.evaluation.plots import report_figures

    (_, success), (_, precision) = report_figures(report, attribute, size=4.0, font=9, short_titles=True,
                                                  palette=palette)
    plt.close(precision)
    return _figure_uri(success, dpi=80)


def _sequence_rows(report: Report, benchmark: Optional[Benchmark], names: List[str]) -> List[dict]:
    """Per sequence, each tracker's AUC; the sequence with the lowest mean AUC first."""
    trackers = [report.trackers[n] for n in names]
    if not trackers or not all(t.per_sequence for t in trackers):
        return []
    by_name = {s.name: s for s in benchmark} if benchmark is not None else {}
    rows = []
    for sequence in trackers[0].per_sequence:
        aucs = [t.per_sequence[sequence].success_auc for t in trackers]
        found = by_name.get(sequence)
        picture = None
        if found is not None and found.frame_paths:
            picture = thumbnail(found.frame_paths[0], found.ground_truth[0])
        rows.append({"name": sequence, "mean": _cell(float(np.mean(aucs))), "cells": [_cell(a) for a in aucs],
                     "thumbnail": picture, "attributes": " ".join(found.attributes) if found is not None else ""})
    rows.sort(key=lambda r: (float(r["mean"]["value"] or "nan"), r["name"]))
    return rows


def render_html(reports: Seq[Report], benchmarks: Seq[Optional[Benchmark]], mean: Optional[Report] = None) -> str:
    """The page for ``reports`` (each with the benchmark it was scored on, for thumbnails and
    attributes; None where unknown) and their ``mean``."""
    try:
        import jinja2
    except ImportError:
        raise InputError("--html needs Jinja2: pip install jinja2") from None
    from hift import __version__

    pairs: List[Tuple[Report, Optional[Benchmark]]] = list(zip(reports, benchmarks))
    if mean is not None:
        pairs.append((mean, None))
    environment = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(Path(__file__).with_name("templates"))),
        autoescape=jinja2.select_autoescape(["html", "j2"]), trim_blocks=True, lstrip_blocks=True,
        undefined=jinja2.StrictUndefined)
    template = environment.get_template("report.html.j2")
    from hift.evaluation.plots import run_palette

    palette = run_palette(reports)
    sections = [_section(i, r, b, palette) for i, (r, b) in enumerate(pairs)]
    title = ", ".join(r.dataset for r in reports)
    return template.render(title=title, sections=sections, version=__version__,
                           conventions=sorted({r.convention for r in reports}))


def write_html(path: Union[str, Path], reports: Seq[Report], benchmarks: Seq[Optional[Benchmark]],
               mean: Optional[Report] = None) -> Path:
    """Render the page and write it atomically to ``path``."""
    from hift.io.atomic import write_text_atomic

    write_text_atomic(path, render_html(reports, benchmarks, mean))
    return Path(path)
