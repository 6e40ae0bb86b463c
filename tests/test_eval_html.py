"""`hift eval --html`: the report's numbers equal `hift eval --json`, it needs no network, and it
renders in headless Chromium (plots drawn, tables complete)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path
from hift.cli.main import main

SEQUENCES = ("Gull2", "MountainBike6", "Surfing06")
SHIPPED = ("AutoTrack", "LightTrack", "NanoTrack", "SiamAPN", "SiamAPN++", "SiamTPN")


class _Tables(HTMLParser):
    """Rows of every table by id: each row a list of (text, data-value) cells; and every src/href."""

    def __init__(self):
        super().__init__()
        self.tables, self.sources, self.table, self.row, self.cell = {}, [], None, None, None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        for key in ("src", "href"):
            if key in attrs:
                self.sources.append(attrs[key])
        if tag == "table":
            self.table = self.tables.setdefault(attrs.get("id"), [])
        elif tag == "tr" and self.table is not None:
            self.row = []
        elif tag in ("td", "th") and self.row is not None:
            self.cell = ["", attrs.get("data-value"), tag, attrs]

    def handle_data(self, data):
        if self.cell is not None:
            self.cell[0] += data

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self.cell is not None:
            self.row.append(self.cell)
            self.cell = None
        elif tag == "tr" and self.row is not None:
            if self.row[0][2] == "td":
                self.table.append(self.row)
            self.row = None
        elif tag == "table":
            self.table = None


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The six shipped trackers plus a fresh KCF run (which has _time.txt files) on the shared DTB70."""
    root = shared_path("data", "benchmarks", "DTB70")
    shipped = shared_path("data", "benchmarks", "results", "DTB70")
    out = tmp_path_factory.mktemp("html")
    for name in SHIPPED:
        shutil.copytree(shipped / name, out / "results" / "DTB70" / name)
    assert main(["test", "--dataset", "DTB70", "--root", str(root), "--tracker", "kcf", "--results",
                 str(out / "results"), "--quiet", "--threads", "1"]) == 0
    assert main(["eval", "--dataset", "DTB70", "--root", str(root), "--results", str(out / "results"),
                 "--json", str(out / "r.json"), "--html", str(out / "report.html"), "--quiet"]) == 0
    return out / "report.html", json.loads((out / "r.json").read_text())


def test_report_numbers_equal_the_json(report):
    page, scores = report
    tables = _Tables()
    tables.feed(page.read_text())
    trackers = scores["trackers"]
    overall = tables.tables["d0-overall"]
    assert [row[0][0].strip() for row in overall] == list(trackers)  # ranked by AUC, as in --json
    for row in overall:
        expected = trackers[row[0][0].strip()]
        auc, p20, norm, fps, count = (cell[1] for cell in row[1:])
        assert float(auc) == expected["success_auc"] and float(p20) == expected["precision_20"]
        assert float(norm) == expected["norm_precision_20"] and int(count) == expected["sequences"] == 3
        assert (fps == "") == (expected["fps"] is None) and (fps == "" or float(fps) == expected["fps"])
        assert row[1][0] == f"{expected['success_auc']:.3f}"
    assert trackers["kcf"]["fps"] > 0
    for metric in ("success_auc", "precision_20"):
        attribute_rows = tables.tables[f"d0-attributes-{metric}"]
        assert len(attribute_rows) == len(trackers)
        codes = sorted(trackers["AutoTrack"]["attributes"])
        for row in attribute_rows:
            expected = trackers[row[0][0].strip()]["attributes"]
            assert len(row) == 1 + len(codes)
            assert sorted(float(c[1]) for c in row[1:]) == sorted(expected[a][metric] for a in codes)
    sequences = tables.tables["d0-sequences"]
    assert sorted(row[0][0] for row in sequences) == sorted(SEQUENCES)
    means = [float(row[3][1]) for row in sequences]
    assert means == sorted(means)  # the worst sequence first
    for row in sequences:
        assert np.isclose(float(row[3][1]), np.mean([float(c[1]) for c in row[4:]]))


def test_report_is_self_contained(report):
    page, _ = report
    tables = _Tables()
    text = page.read_text()
    tables.feed(text)
    assert tables.sources and all(s.startswith("data:image/") for s in tables.sources)
    assert sum(s.startswith("data:image/jpeg") for s in tables.sources) == len(SEQUENCES)  # thumbnails
    assert "http://" not in text and "https://" not in text and "<link" not in text
    assert "Convention: hift" in text and "DTB70 (3 sequences)" in text


_PROBE = """
<script>
// test probe: where the plots lie, whether they decoded, and the order after sorting by success AUC
window.addEventListener("load", function () {
  var plots = Array.prototype.map.call(document.querySelectorAll("img.plot"), function (img) {
    var r = img.getBoundingClientRect();
    return [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height, img.naturalWidth];
  });
  var heading = document.querySelector("#d0-overall thead th:nth-child(2)");
  heading.click(); heading.click();  // descending, then ascending
  var ascending = Array.prototype.map.call(document.querySelectorAll("#d0-overall tbody tr"),
                                           function (tr) { return tr.dataset.tracker; });
  var probe = document.createElement("pre");
  probe.id = "probe";
  probe.textContent = JSON.stringify({plots: plots, ascending: ascending});
  document.body.appendChild(probe);
});
</script>
"""


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    pytest.skip("needs headless Chromium (Debian: apt-get install chromium; .ci/run installs it); not found")


def _browse(browser, page: Path, *what):
    command = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--mute-audio",
               "--force-device-scale-factor=1", "--window-size=1280,6000", "--virtual-time-budget=5000",
               *what, page.as_uri()]
    # its own session: Chromium's helper processes stay out of the test process's group
    done = subprocess.run(command, capture_output=True, text=True, timeout=120, start_new_session=True)
    if done.returncode != 0:
        pytest.skip(f"headless Chromium could not run here: {done.stderr.strip().splitlines()[-1:]}")
    return done.stdout


def test_report_renders_in_headless_chromium(report, tmp_path):
    import cv2

    browser = _chromium()
    page, scores = report
    probed = tmp_path / "probed.html"
    probed.write_text(page.read_text().replace("</body>", _PROBE + "</body>"))
    dom = _browse(browser, probed, "--dump-dom")
    tables = _Tables()
    tables.feed(dom)
    assert len(tables.tables["d0-overall"]) == len(scores["trackers"])  # the rows, as the browser built them
    assert len(tables.tables["d0-sequences"]) == len(SEQUENCES)
    probe = json.loads(dom.split('<pre id="probe">', 1)[1].split("</pre>", 1)[0].replace("&quot;", '"'))
    by_auc = sorted(scores["trackers"], key=lambda n: scores["trackers"][n]["success_auc"])
    assert probe["ascending"] == by_auc  # the table sorts on a click
    # 2 overall plots + the speed chart + one per attribute
    attributes = len(scores["trackers"]["AutoTrack"]["attributes"])
    assert len(probe["plots"]) == 3 + attributes

    shot = Path(os.environ.get("HIFT_REPORT_SCREENSHOT", tmp_path / "report.png"))
    _browse(browser, probed, f"--screenshot={shot}")
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[1] == 1280
    for left, top, width, height, natural in probe["plots"]:
        assert natural > 0 and width > 100 and height > 100  # decoded and laid out
        area = image[int(top) + 2:int(top + height) - 2, int(left) + 2:int(left + width) - 2]
        assert area.size, "a plot lies outside the screenshot"
        ink = (area.min(axis=2) < 200).mean()  # axes, grid, curves and labels
        coloured = int((area.max(axis=2).astype(int) - area.min(axis=2) > 80).sum())  # lines and markers
        assert ink > 0.02 and coloured > 50, (left, top, ink, coloured)


def test_one_tracker_keeps_one_colour_in_every_plot():
    import matplotlib.pyplot as plt

    from hift.evaluation.benchmarks import load_benchmark
    from hift.evaluation.plots import report_figures, run_palette
    from hift.evaluation.report import evaluate

    benchmark = load_benchmark("DTB70", shared_path("data", "benchmarks", "DTB70"))
    results = shared_path("data", "benchmarks", "results")
    report = evaluate(benchmark, results, list(SHIPPED))
    palette = run_palette([report, evaluate(benchmark, results, ["SiamAPN", "AutoTrack"])])
    seen = {}
    for attribute in (None, "OCC", "SOA", "MB"):  # the rank of a tracker differs from plot to plot
        for _, fig in report_figures(report, attribute, palette=palette):
            for line in fig.axes[0].get_lines():
                name = line.get_label().split("] ", 1)[1]
                seen.setdefault(name, set()).add(line.get_color() if isinstance(line.get_color(), str)
                                                 else tuple(line.get_color()))
            plt.close(fig)
    assert set(seen) == set(SHIPPED)
    assert all(len(colours) == 1 for colours in seen.values()), seen
    assert len({next(iter(c)) for c in seen.values()}) == len(SHIPPED)  # and no two share one


def test_report_of_two_datasets_and_their_mean(tmp_path, capsys):
    results = shared_path("data", "benchmarks", "results")
    page = tmp_path / "two.html"
    assert main(["eval", "--dataset", "DTB70", "--dataset", "UAV20L", "--root",
                 str(shared_path("data", "benchmarks", "DTB70")), "--root",
                 str(shared_path("data", "benchmarks", "annotations", "UAV20L")), "--results", str(results),
                 "--json", str(tmp_path / "two.json"), "--html", str(page), "--quiet"]) == 0
    assert "UAV20L: no first-frame thumbnails" in capsys.readouterr().err  # annotations only: said, not fatal
    scores = json.loads((tmp_path / "two.json").read_text())
    tables = _Tables()
    tables.feed(page.read_text())
    for index, data in enumerate(scores["datasets"] + [scores["mean"]]):
        rows = tables.tables[f"d{index}-overall"]
        assert {r[0][0].strip(): float(r[1][1]) for r in rows} == {n: t["success_auc"] for n, t in data["trackers"].items()}
    uav20l = tables.tables["d1-sequences"]
    assert len(uav20l) == 20 and all(len(r) == 2 + len(scores["datasets"][1]["trackers"]) for r in uav20l)
    assert "d2-sequences" not in tables.tables  # the mean has no sequences of its own
