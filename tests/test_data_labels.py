"""Training targets against the published implementation's vectors (shared/reference/labels.npz)."""

import numpy as np
import pytest

from conftest import shared_path
from hift.data.labels import (
    IGNORE, NEGATIVE, POSITIVE, UNUSED, circular_map, cls1_structure, grid_extent, label_counts, make_targets,
)

BOXES = ("box0", "box1", "box2", "box3")


@pytest.fixture(scope="module")
def reference():
    return np.load(shared_path("reference", "labels.npz"))


@pytest.mark.parametrize("name", BOXES)
def test_targets_match_reference(reference, name):
    box = reference[name]
    targets = make_targets(box, np.random.default_rng(0))
    np.testing.assert_allclose(targets["loc_target"], reference[f"{name}_loc_target"], atol=1e-5, rtol=0)
    np.testing.assert_allclose(targets["cls2_target"], reference[f"{name}_cls2_target"], atol=1e-6, rtol=0)
    cls1 = targets["cls1_label"]
    np.testing.assert_array_equal(cls1 == POSITIVE, reference[f"{name}_cls1_positive"])
    np.testing.assert_array_equal(targets["loc_weight"] > 0, reference[f"{name}_loc_weight_nonzero"])
    if name != "box2":  # box2's ignore band is the published wrap-around quirk (not normative)
        np.testing.assert_array_equal(cls1 == IGNORE, reference[f"{name}_cls1_ignore"])
        np.testing.assert_array_equal((cls1 == NEGATIVE) | (cls1 == UNUSED),
                                      reference[f"{name}_cls1_negative_or_unused"])


def test_ignore_band_is_clamped_at_grid_edge(reference):
    # box2 spans columns 0..10 and rows 0..10; the band [idx - 2, idx + 2] clamps to the whole grid,
    # so every non-positive cell is ignored (the published code kept only 4 wrapped corner cells).
    structure = cls1_structure(grid_extent(reference["box2"]))
    positive = reference["box2_cls1_positive"][0]
    np.testing.assert_array_equal(structure == POSITIVE, positive)
    np.testing.assert_array_equal(structure == IGNORE, ~positive)
    # one-sided case: a box touching the left edge gets a band only where it exists
    extent = grid_extent([40, 100, 150, 180])  # columns 0..5, rows 2..7
    assert (extent.x1, extent.x2, extent.y1, extent.y2) == (0, 5, 2, 7)
    band = cls1_structure(extent)
    assert (band[:, 7:] == UNUSED).all() and (band[:1] == UNUSED).all() and (band[9:] == UNUSED).all()
    assert (band[1:9, 0:7] != UNUSED).all()


def test_single_cell_box_gets_centre_target():
    box = [130.0, 130.0, 140.0, 140.0]  # grid cell (4, 4) only
    extent = grid_extent(box)
    assert extent.width == extent.height == 1
    targets = make_targets(box, np.random.default_rng(1))
    cls2, weight = targets["cls2_target"][0], targets["loc_weight"][0]
    assert cls2[4, 4] == 1.0 and cls2.sum() == 1.0
    assert weight[4, 4] == 1.0 and weight.sum() == 1.0
    assert targets["cls1_label"][0, 4, 4] == POSITIVE


def test_random_parts_follow_the_published_counts(reference):
    box = reference["box0"]
    for seed in range(5):
        targets = make_targets(box, np.random.default_rng(seed))
        pos, neg, unused, ignored = label_counts(targets["cls1_label"])
        assert neg == int(2.5 * pos)
        assert pos + neg + unused + ignored == 121
        circle = circular_map(grid_extent(box), 1.5)
        central = circle > 0.8
        boosted = targets["loc_weight"][0] == 1.5
        assert boosted.sum() == central.sum() // 4 and (central | ~boosted).all()
        keep = ~boosted
        np.testing.assert_allclose(targets["loc_weight"][0][keep], circle[keep], atol=1e-6)
    # the generator decides everything: same seed, same targets; other seed, other negatives
    a = make_targets(box, np.random.default_rng(7))
    b = make_targets(box, np.random.default_rng(7))
    c = make_targets(box, np.random.default_rng(8))
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["cls1_label"], c["cls1_label"])


def test_negatives_limited_by_available_cells(reference):
    targets = make_targets(reference["box2"], np.random.default_rng(0))
    pos, neg, unused, ignored = label_counts(targets["cls1_label"])
    assert (pos, neg, unused, ignored) == (49, 0, 0, 72)


def test_rectangle_label_covers_grid_rectangle(reference):
    box = reference["box0"]  # columns 2..7, rows 2..6
    circular = make_targets(box, np.random.default_rng(3))
    rectangle = make_targets(box, np.random.default_rng(3), cls2_label="rectangle")
    expected = np.zeros((11, 11), np.float32)
    expected[2:7, 2:8] = 1
    np.testing.assert_array_equal(rectangle["cls2_target"][0], expected)
    for key in ("cls1_label", "loc_target", "loc_weight"):
        np.testing.assert_array_equal(rectangle[key], circular[key])
    with pytest.raises(ValueError):
        make_targets(box, np.random.default_rng(0), cls2_label="square")


def test_negative_pair_has_no_positive_and_no_regression(reference):
    box = reference["box1"]
    targets = make_targets(box, np.random.default_rng(0), negative=True)
    pos, neg, unused, ignored = label_counts(targets["cls1_label"])
    assert pos == 0 and ignored == 0
    assert neg == 9 + int(9 * 2.5)  # the 9 would-be positives plus 2.5 x as many others
    assert (targets["cls1_label"][0][reference["box1_cls1_positive"][0]] == NEGATIVE).all()
    assert not targets["cls2_target"].any() and not targets["loc_weight"].any()
