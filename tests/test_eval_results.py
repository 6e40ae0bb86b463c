"""Result files: tolerant reading (separators, NaN), precise errors on garbage, atomic round trip."""

from __future__ import annotations

import numpy as np
import pytest

from hift.errors import InputError
from hift.evaluation.results import (ResultWarning, find_time_file, parse_boxes, read_boxes, read_times,
                                     write_boxes, write_times)


@pytest.mark.parametrize("text", [
    "1,2,3,4\n5,6,7,8\n",
    "1\t2\t3\t4\n5\t6\t7\t8",
    "1 2 3 4\n5  6 7 8\n\n\n",
    "1, 2, 3, 4\r\n5,6,7,8\r\n",
    "1,2\t3 4\n5 ,6, 7,8\n",
    "[1,2,3,4]\n[5,6,7,8]\n",
])
def test_separators_are_tolerated(text):
    assert np.array_equal(parse_boxes(text, "r.txt"), [[1, 2, 3, 4], [5, 6, 7, 8]])


def test_nan_is_kept_with_a_warning_naming_the_line():
    with pytest.warns(ResultWarning, match=r"r.txt:2: 1 line"):
        boxes = parse_boxes("1,2,3,4\nnan,nan,nan,nan\n5,6,7,8\n", "r.txt")
    assert np.isnan(boxes[1]).all() and boxes[2, 0] == 5
    with pytest.warns(ResultWarning, match=r"r.txt:1: 2 line"):
        parse_boxes("NaN\tNaN\tNaN\tNaN\n1 2 3 4\nnan nan nan nan\n", "r.txt")


@pytest.mark.parametrize("text, where", [
    ("1,2,3,4\n1,2,3\n", "r.txt:2: expected 4 numbers"),
    ("1,2,3,4\n1,2,3,4,5\n", "r.txt:2: expected 4 numbers"),
    ("1,2,3,4\nhello,2,3,4\n", "r.txt:2: not a number"),
    ("1,2,3,4\n\n1,2,3,4\n", "r.txt:2: blank line"),
    ("1,2,inf,4\n", "r.txt:1: infinite"),
    ("", "r.txt: no boxes"),
])
def test_garbage_is_an_input_error_naming_file_and_line(text, where):
    with pytest.raises(InputError) as error:
        parse_boxes(text, "r.txt")
    assert where in str(error.value)
    assert "\n" not in str(error.value)


def test_round_trip_and_length_check(tmp_path):
    boxes = np.array([[1.23456, 2, 3, 4], [5, 6, 7.5, 8]])
    path = tmp_path / "DTB70" / "x" / "seq.txt"
    write_boxes(path, boxes)
    assert path.read_text().splitlines()[0] == "1.2346,2.0000,3.0000,4.0000"
    assert np.allclose(read_boxes(path), boxes, atol=1e-4)
    with pytest.raises(InputError, match="2 boxes but the ground truth has 3 frames"):
        read_boxes(path, expected_frames=3)
    assert not list(path.parent.glob(".*.tmp"))           # atomic write leaves no temp file
    write_times(path.with_name("seq_time.txt"), [0.01, 0.02])
    assert find_time_file(path) == path.with_name("seq_time.txt")
    assert np.allclose(read_times(find_time_file(path)), [0.01, 0.02])


def test_got10k_time_file_location(tmp_path):
    path = tmp_path / "seq.txt"
    write_boxes(path, [[1, 2, 3, 4]])
    assert find_time_file(path) is None
    write_times(tmp_path / "times" / "seq_time.txt", [0.5])
    assert find_time_file(path) == tmp_path / "times" / "seq_time.txt"


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_boxes(tmp_path / "nope.txt")
