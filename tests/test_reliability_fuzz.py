"""Hypothesis fuzz of the box and metric functions against independent implementations.

- got10k 0.1.3 itself: ``got10k.utils.metrics.rect_iou`` / ``center_error`` and the curve code of
  its ``ExperimentOTB`` / ``ExperimentUAV123`` for the ``got10k`` convention;
- the pysot-style success / precision / normalized precision of the ``hift`` and ``pysot``
  conventions, written here frame by frame in plain Python floats (no numpy masks);
- box parsing, init-box checks and HiFT's first-frame box against the rules stated directly.

Inputs include NaN rows, zero and negative sizes, boxes touching or crossing the image border
(x or y exactly 0, negative) and boxes far away. Examples are bounded so the file runs in seconds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hift.errors import InputError
from hift.evaluation import conventions as conv
from hift.evaluation.experiment import axis_aligned_init_box
from hift.evaluation.results import parse_boxes
from hift.tracking.boxes import check_init_box, parse_box

got10k_metrics = pytest.importorskip("got10k.utils.metrics")
from got10k.experiments.otb import ExperimentOTB  # noqa: E402
from got10k.experiments.uav123 import ExperimentUAV123  # noqa: E402

NAN = float("nan")
# coordinates: ordinary values, the border (0), just inside/outside it, far away
COORD = st.one_of(st.floats(-60, 400, allow_nan=False), st.sampled_from([0.0, -0.5, 0.5, 1.0, -1.0, 1e4]))
SIZE = st.one_of(st.floats(-20, 300, allow_nan=False), st.sampled_from([0.0, 1.0, -1.0, 0.5, 1e-9]))
BOX = st.one_of(st.tuples(COORD, COORD, SIZE, SIZE), st.just((NAN, NAN, NAN, NAN)),
                st.tuples(COORD, st.just(NAN), SIZE, SIZE))
SETTINGS = settings(max_examples=100, deadline=None)


@st.composite
def paired_boxes(draw, min_size=1, max_size=25):
    """(result, ground truth) arrays of the same length; results sometimes equal the ground truth."""
    n = draw(st.integers(min_size, max_size))
    gt = np.array(draw(st.lists(BOX, min_size=n, max_size=n)), dtype=np.float64)
    result = np.array(draw(st.lists(BOX, min_size=n, max_size=n)), dtype=np.float64)
    same = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    result[same] = gt[same]  # exact overlaps: IoU 1, distance 0 (the thresholds' edges)
    return result, gt


# --- IoU and centre error: got10k's own functions ---------------------------------------------------

@SETTINGS
@given(paired_boxes())
def test_iou_got10k_equals_got10k_rect_iou(pair):
    result, gt = pair
    with np.errstate(invalid="ignore"):
        theirs = got10k_metrics.rect_iou(result.copy(), gt.copy())
    np.testing.assert_array_equal(conv.box_iou_got10k(result, gt), theirs)


@SETTINGS
@given(paired_boxes())
def test_centre_distance_equals_got10k_center_error(pair):
    result, gt = pair
    theirs = got10k_metrics.center_error(result, gt)
    ours = conv.centre_distance(conv.box_centres(result), conv.box_centres(gt))
    np.testing.assert_array_equal(ours, theirs)


def _got10k_curves(result, gt, dataset):
    """got10k 0.1.3's report() arithmetic for one sequence: first box = GT, then its _calc_* methods."""
    experiment_class = ExperimentUAV123 if dataset in conv.GOT10K_NAN_DROPPING else ExperimentOTB
    experiment = experiment_class.__new__(experiment_class)  # no dataset on disk needed
    experiment.nbins_iou, experiment.nbins_ce = 21, 51
    boxes = result.copy()
    boxes[0] = gt[0]
    with np.errstate(invalid="ignore"):
        ious, errors = experiment._calc_metrics(boxes, gt)
        return experiment._calc_curves(ious, errors)


@SETTINGS
@given(paired_boxes(), st.sampled_from(["UAV123", "UAV20L", "DTB70", "OTB100", "folder"]))
def test_got10k_convention_equals_got10k_experiments(pair, dataset):
    result, gt = pair
    gt[0] = np.abs(np.nan_to_num(gt[0], nan=5.0)) + [0, 0, 1, 1]  # a benchmark starts on a real box
    success, precision = _got10k_curves(result, gt, dataset)
    scores = conv.score_sequence(result, gt, "got10k", dataset)
    np.testing.assert_allclose(scores.success_curve, success, rtol=0, atol=1e-12)
    np.testing.assert_allclose(scores.precision_curve, precision, rtol=0, atol=1e-12)
    assert scores.success_auc == pytest.approx(float(np.mean(success)), abs=1e-12)
    assert scores.precision_20 == pytest.approx(float(precision[20]), abs=1e-12)


# --- the pysot-style conventions, frame by frame ------------------------------------------------

PYSOT_OVERLAPS = np.arange(0, 1.05, 0.05)     # pysot-toolkit's thresholds, rounding included
PYSOT_PIXELS = np.arange(0, 51, 1)
PYSOT_NORMALIZED = np.arange(0, 51, 1) / 100.0


def _frame_iou(r, g):
    """pysot's overlap ratio of one pair without the +1 pixel, None where it is NaN."""
    if any(math.isnan(v) for v in (*r, *g)):
        return None
    left, right = max(r[0], g[0]), min(r[0] + r[2], g[0] + g[2])
    top, bottom = max(r[1], g[1]), min(r[1] + r[3], g[1] + g[3])
    inter = max(0.0, right - left) * max(0.0, bottom - top)
    union = g[2] * g[3] + r[2] * r[3] - inter
    if union == 0:
        return None  # 0 / 0
    return max(min(1.0, inter / union), 0.0)


def _centre(box, scale=(1.0, 1.0)):
    return ((box[0] + (box[2] - 1) / 2) / scale[0], (box[1] + (box[3] - 1) / 2) / scale[1])


def _hit_fraction(values, thresholds, n_frames, better):
    """For each threshold, the fraction of n_frames whose value passes (None never passes; 'always' always)."""
    curve = []
    for t in thresholds:
        hits = sum(1 for v in values if v == "always" or (v is not None and better(v, t)))
        curve.append(hits / n_frames)
    return np.array(curve)


def independent_pysot_scores(result, gt, rule, absent=None):
    """Success, precision and normalized precision curves as the pysot-toolkit family defines them.

    Success: a frame whose GT fails the rule's test (hift: w > 0 and h > 0; pysot: x, y, w, h > 0;
    NaN fails) fails every threshold. Precision: a frame whose GT centre is not > 0 in both
    coordinates passes every threshold. Absent frames are left out; the denominator is all frames.
    """
    n_frames = len(gt)
    ious, distances, norm_distances = [], [], []
    for index, (r, g) in enumerate(zip(result.tolist(), gt.tolist())):
        if absent is not None and absent[index]:
            continue
        valid = (g[2] > 0 and g[3] > 0) if rule == "hift" else all(v > 0 for v in g)
        ious.append(_frame_iou(r, g) if valid else None)
        for out, scale in ((distances, (1.0, 1.0)), (norm_distances, (g[2] + 1e-16, g[3] + 1e-16))):
            gc, rc = _centre(g, scale), _centre(r, scale)
            if not (gc[0] > 0 and gc[1] > 0):
                out.append("always")
            else:
                d = math.sqrt((gc[0] - rc[0]) ** 2 + (gc[1] - rc[1]) ** 2)
                out.append(None if math.isnan(d) else d)
    return (_hit_fraction(ious, PYSOT_OVERLAPS, n_frames, lambda v, t: v > t),
            _hit_fraction(distances, PYSOT_PIXELS, n_frames, lambda v, t: v <= t),
            _hit_fraction(norm_distances, PYSOT_NORMALIZED, n_frames, lambda v, t: v <= t))


@SETTINGS
@given(paired_boxes(), st.sampled_from(["hift", "pysot"]), st.data())
def test_hift_and_pysot_conventions_equal_frame_by_frame_implementation(pair, rule, data):
    result, gt = pair
    absent = None
    if data.draw(st.booleans()):  # LaSOT / GOT-10k absence flags
        absent = np.array(data.draw(st.lists(st.booleans(), min_size=len(gt), max_size=len(gt))))
    success, precision, normalized = independent_pysot_scores(result, gt, rule, absent)
    scores = conv.score_sequence(result, gt, rule, "folder", absent)
    np.testing.assert_allclose(scores.success_curve, success, rtol=0, atol=1e-12)
    np.testing.assert_allclose(scores.precision_curve, precision, rtol=0, atol=1e-12)
    np.testing.assert_allclose(scores.norm_precision_curve, normalized, rtol=0, atol=1e-12)
    assert scores.n_frames == len(gt)


@SETTINGS
@given(paired_boxes(max_size=10), st.integers(1, 4), st.sampled_from(conv.CONVENTIONS))
def test_mean_over_sequences_weighs_each_sequence_once(pair, copies, convention):
    """Repeating a sequence does not change the mean; the mean of two is the plain average."""
    result, gt = pair
    gt[0] = np.abs(np.nan_to_num(gt[0], nan=5.0)) + [0, 0, 1, 1]
    one = conv.score_sequence(result, gt, convention, "DTB70")
    other = conv.score_sequence(result[::-1], gt[::-1], convention, "DTB70")
    repeated = conv.mean_scores([one] * copies)
    np.testing.assert_allclose(repeated.success_curve, one.success_curve, atol=1e-12)
    both = conv.mean_scores([one, other])
    assert both.success_auc == pytest.approx((one.success_auc + other.success_auc) / 2, abs=1e-12)
    assert 0.0 <= one.success_auc <= 1.0 and 0.0 <= one.precision_20 <= 1.0


# --- boxes: parsing, init checks, HiFT's first-frame box ---------------------------------------

FINITE = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
SEPARATORS = st.sampled_from([",", ", ", " ", "\t", " ,", "  "])


@SETTINGS
@given(st.lists(st.tuples(FINITE, FINITE, FINITE, FINITE) | st.just((NAN, NAN, NAN, NAN)), min_size=1, max_size=20),
       st.data())
def test_parse_boxes_reads_any_separator_and_nan(rows, data):
    lines = []
    for row in rows:
        seps = [data.draw(SEPARATORS) for _ in range(3)]
        values = [repr(v) if not math.isnan(v) else data.draw(st.sampled_from(["nan", "NaN"])) for v in row]
        lines.append(values[0] + seps[0] + values[1] + seps[1] + values[2] + seps[2] + values[3])
    text = "\n".join(lines) + data.draw(st.sampled_from(["", "\n", "\n\n"]))
    boxes = parse_boxes(text, "r.txt", warn_nan=False)
    np.testing.assert_array_equal(boxes, np.array(rows, dtype=np.float64))


@SETTINGS
@given(st.lists(st.one_of(FINITE, st.just(NAN), st.just(float("inf"))), min_size=0, max_size=6), st.data())
def test_parse_box_accepts_exactly_four_finite_values_with_positive_size(values, data):
    text = data.draw(st.sampled_from([",", ", ", " "])).join(repr(v) for v in values)
    valid = (len(values) == 4 and all(math.isfinite(v) for v in values) and values[2] > 0 and values[3] > 0)
    if valid:
        assert parse_box(text) == tuple(values)
    else:
        with pytest.raises(InputError) as error:
            parse_box(text)
        assert "\n" not in str(error.value) and str(error.value).startswith("--init:")


@SETTINGS
@given(st.tuples(COORD, COORD, SIZE, SIZE), st.integers(1, 400), st.integers(1, 400))
def test_init_box_is_accepted_iff_it_overlaps_the_frame(box, height, width):
    """... and is at least a pixel wide and high (a sub-pixel box gives an empty template crop)."""
    x, y, w, h = box
    overlaps = w >= 1 and h >= 1 and x < width and y < height and x + w > 0 and y + h > 0
    if overlaps:
        check_init_box(box, (height, width, 3))
    else:
        with pytest.raises(InputError):
            check_init_box(box, (height, width, 3))


@SETTINGS
@given(st.floats(-100, 500), st.floats(-100, 500), st.floats(1, 200), st.floats(1, 200), st.floats(-math.pi, math.pi))
def test_first_frame_box_of_a_polygon_keeps_centre_area_and_aspect(cx, cy, a, b, angle):
    """pysot's get_axis_aligned_bbox: the box with the polygon's centre, the rotated rectangle's
    area (minus the +1 on each side) and the aspect of its axis-aligned hull; HiFT then uses
    x = cx - (w - 1) / 2. Checked here from those properties, not from the formula."""
    c, s = math.cos(angle), math.sin(angle)
    corners = [(cx + c * u - s * v, cy + s * u + c * v) for u, v in ((-a / 2, -b / 2), (a / 2, -b / 2),
                                                                       (a / 2, b / 2), (-a / 2, b / 2))]
    region = [coordinate for corner in corners for coordinate in corner]
    x, y, w, h = axis_aligned_init_box(region)
    xs, ys = region[0::2], region[1::2]
    hull_w, hull_h = max(xs) - min(xs), max(ys) - min(ys)
    assert (w - 1) * (h - 1) == pytest.approx(a * b, rel=1e-9)
    assert (w - 1) * hull_h == pytest.approx((h - 1) * hull_w, rel=1e-9, abs=1e-9)
    assert x + (w - 1) / 2 == pytest.approx(cx, abs=1e-9) and y + (h - 1) / 2 == pytest.approx(cy, abs=1e-9)
    # a 4-value box: the same centre convention, size unchanged
    assert axis_aligned_init_box([cx, cy, a, b]) == pytest.approx((cx + 0.5, cy + 0.5, a, b))
