"""`hift test --workers N` and `--shard K/N` write the same result boxes as one process."""

from __future__ import annotations

import shutil

import pytest

from conftest import shared_path
from hift.cli.main import main
from hift.errors import InputError
from hift.evaluation.parallel import parse_shard, shard_names, threads_per_worker

SEQUENCES = ("Gull2", "MountainBike6", "Surfing06")


def _mini_benchmark(folder, frames):
    """The first ``frames`` frames of the three shared DTB70 sequences as a `folder` benchmark."""
    source = shared_path("data", "benchmarks", "DTB70")
    for name in SEQUENCES:
        (folder / name / "img").mkdir(parents=True)
        for image in sorted((source / name / "img").iterdir())[:frames]:
            shutil.copy(image, folder / name / "img" / image.name)
        lines = (source / name / "groundtruth_rect.txt").read_text().splitlines()[:frames]
        (folder / name / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return folder


def _run(root, results, tracker, *extra):
    assert main(["test", "--dataset", "folder", "--root", str(root), "--tracker", tracker,
                 "--results", str(results), "--quiet", *extra]) == 0
    return results / "folder" / tracker


def _assert_same_boxes(one, other, names=SEQUENCES):
    for name in names:
        assert (other / f"{name}.txt").read_bytes() == (one / f"{name}.txt").read_bytes(), name
        assert len((other / f"{name}_time.txt").read_text().split()) == len((one / f"{name}.txt").read_text().split())


def test_workers_and_shards_write_the_boxes_of_one_process(tmp_path):
    root = _mini_benchmark(tmp_path / "data", 40)
    single = _run(root, tmp_path / "one", "csrt")
    _assert_same_boxes(single, _run(root, tmp_path / "two", "csrt", "--workers", "2"))
    shared = tmp_path / "shards"  # two jobs, one results folder
    _run(root, shared, "csrt", "--shard", "1/2")
    first = sorted(p.name for p in (shared / "folder" / "csrt").glob("*_time.txt"))
    assert 0 < len(first) < len(SEQUENCES)
    _run(root, shared, "csrt", "--shard", "2/2", "--workers", "2")
    _assert_same_boxes(single, shared / "folder" / "csrt")
    assert sorted(p.name for p in (shared / "folder" / "csrt").iterdir()) == sorted(p.name for p in single.iterdir())


def test_hift_in_two_workers_equals_one_process_at_the_same_threads(tmp_path):
    # PyTorch's sums depend on its thread count in the last digits, so both runs use one thread per process
    root = _mini_benchmark(tmp_path / "data", 5)
    single = _run(root, tmp_path / "one", "hift", "--threads", "1")
    _assert_same_boxes(single, _run(root, tmp_path / "two", "hift", "--threads", "1", "--workers", "2"))


def test_shards_are_disjoint_stable_and_cover_all():
    names = [f"seq{i:02d}" for i in range(11)]
    shares = [shard_names(names, k, 3) for k in (1, 2, 3)]
    assert sorted(sum(shares, [])) == names
    assert [len(s) for s in shares] == [4, 4, 3]
    shuffled = names[::-1]  # another listing order on another machine: the same shares
    assert [sorted(shard_names(shuffled, k, 3)) for k in (1, 2, 3)] == shares


@pytest.mark.parametrize("text", ["0/2", "3/2", "1", "a/b", "1/0", "-1/2"])
def test_bad_shard_is_an_input_error(text):
    with pytest.raises(InputError, match="--shard"):
        parse_shard(text)


def test_threads_default_to_the_cores_shared_out():
    assert threads_per_worker(1, 3) == 3
    assert threads_per_worker(10 ** 6) == 1
    with pytest.raises(InputError, match="--workers"):
        threads_per_worker(0)


def test_bad_workers_on_the_command_line_exits_2(tmp_path, capsys):
    root = shared_path("data", "benchmarks", "DTB70")
    assert main(["test", "--dataset", "DTB70", "--root", str(root), "--tracker", "kcf",
                 "--results", str(tmp_path), "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
    assert main(["test", "--dataset", "DTB70", "--root", str(root), "--tracker", "kcf",
                 "--results", str(tmp_path), "--shard", "3/2"]) == 2
    assert not any(tmp_path.iterdir())
