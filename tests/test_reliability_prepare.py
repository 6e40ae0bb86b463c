"""``hift prepare`` re-runs and options, the crop511 reader's crop size, and raw GOT-10k folders
of another layout: each refused with one clear line, never a silently wrong cache or late failure."""

import json

import cv2
import numpy as np
import pytest

from hift.cli.main import main
from hift.data.prepare import SETTINGS_FILE, prepare
from hift.data.sources import SourceConfig, build_source
from hift.errors import InputError

BOX = (101.0, 61.0, 40.0, 24.0)


def frame(path, seed=0, size=(200, 300)):
    path.parent.mkdir(parents=True, exist_ok=True)
    image = (np.random.default_rng(seed).random((size[0], size[1], 3)) * 60).astype(np.uint8)
    x, y, w, h = (int(v) for v in BOX)
    image[y:y + h, x:x + w] = (0, 255, 0)
    assert cv2.imwrite(str(path), image)


def got10k(root, videos=2, frames=2, layout="got10k"):
    """A raw GOT-10k train folder; ``layout="img"`` puts the frames in ``<seq>/img/`` instead."""
    names = [f"GOT-10k_Train_{k:06d}" for k in range(1, videos + 1)]
    root.mkdir(parents=True)
    for n, name in enumerate(names):
        folder = root / name / "img" if layout == "img" else root / name
        for k in range(1, frames + 1):
            frame(folder / f"{k:08d}.jpg", seed=10 * n + k)
        (root / name / "groundtruth.txt").write_text(f"{','.join(map(str, BOX))}\n" * frames)
    return root


def cli(capsys, *argv):
    """(exit code, stdout, stderr) of ``hift`` with ``argv``."""
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def error_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hift: error: "), err
    return lines[0]


def crop_sizes(out):
    return {cv2.imread(str(p)).shape[:2] for p in (out / "crop511").glob("*/*.x.jpg")}


# -- finding 5: a re-run with other crop settings, and the reader's crop size ---------------------


def test_rerun_with_other_crop_settings_is_refused(tmp_path, capsys):
    root = got10k(tmp_path / "got")
    out = tmp_path / "prep"
    prepare("got10k", root, out, workers=1, instance_size=255, progress=False)
    assert json.loads((out / SETTINGS_FILE).read_text()) == {
        "dataset": "got10k", "instance_size": 255, "exemplar_size": 127, "context_amount": 0.5, "quality": 95}
    before = (out / "train.json").read_text()
    code, _, err = cli(capsys, "prepare", "got10k", "--root", str(root), "--out", str(out), "--workers", "1", "--quiet")
    assert code == 2
    line = error_line(err)
    assert "--instance-size 255 (this run: 511)" in line and "another --out" in line
    code, _, err = cli(capsys, "prepare", "got10k", "--root", str(root), "--out", str(out), "--workers", "1",
                       "--quiet", "--instance-size", "255", "--quality", "80")
    assert code == 2 and "--quality 95 (this run: 80)" in error_line(err)
    code, _, err = cli(capsys, "prepare", "lasot", "--root", str(root), "--out", str(out), "--workers", "1", "--quiet",
                       "--instance-size", "255")
    assert code == 2 and "dataset got10k (this run: lasot)" in error_line(err)
    assert crop_sizes(out) == {(255, 255)} and (out / "train.json").read_text() == before
    # the same settings again: crops kept, nothing refused
    again = prepare("got10k", root, out, workers=1, instance_size=255, progress=False)
    assert (again.written, again.kept) == (0, 4)


def test_cache_without_recorded_settings_is_refused(tmp_path):
    root = got10k(tmp_path / "got")
    out = tmp_path / "prep"
    prepare("got10k", root, out, workers=1, progress=False)
    (out / SETTINGS_FILE).unlink()  # a cache of unknown settings (pysot's own, say)
    with pytest.raises(InputError, match="crop settings are unknown; prepare into another --out"):
        prepare("got10k", root, out, workers=1, progress=False)


def test_crop511_source_refuses_crops_of_another_size(tmp_path):
    root = got10k(tmp_path / "got")
    out = tmp_path / "prep"
    prepare("got10k", root, out, workers=1, instance_size=255, progress=False)
    config = dict(kind="crop511", name="got", root=str(out / "crop511"), annotation=str(out / "train.json"))
    with pytest.raises(InputError, match=r"the crop is 255 x 255 pixels but data source 'got' has crop_size 511"):
        build_source(SourceConfig(**config))
    source = build_source(SourceConfig(**config, crop_size=255))
    assert source.read(source.track(0).frames[0]).shape == (255, 255, 3)
    # a crop of another size among right ones: the read fails, it is neither resized nor skipped
    track = source.track(1)
    cv2.imwrite(track.frames[1], np.zeros((511, 511, 3), np.uint8))
    with pytest.raises(InputError, match=r"the crop is 511 x 511 pixels .* crop_size 255"):
        source.read(track.frames[1])
    assert source.skipped == 0


# -- finding 16: options, and a --limit re-run ------------------------------------------------------


@pytest.mark.parametrize("dataset, extra, message", [
    ("got10k", ["--workers", "-3"], "--workers -3: must be at least 1 (or 0 for all CPUs)"),
    ("got10k", ["--limit", "-1"], "--limit -1: must be at least 1"),
    ("got10k", ["--limit", "0"], "--limit 0: must be at least 1"),
    ("got10k", ["--splits", "foo"], "--splits foo: got10k has no splits (--splits applies to vid, coco, ytbb)"),
    ("lasot", ["--splits", "train"], "--splits train: lasot has no splits"),
])
def test_unusable_options_are_refused(tmp_path, capsys, dataset, extra, message):
    root = got10k(tmp_path / "got", videos=1)
    out = tmp_path / "prep"
    code, _, err = cli(capsys, "prepare", dataset, "--root", str(root), "--out", str(out), "--quiet", *extra)
    assert code == 2 and message in error_line(err)
    assert not (out / "train.json").exists() and not (out / "crop511").exists()


def test_limit_rerun_keeps_the_finished_videos(tmp_path, capsys):
    root = got10k(tmp_path / "got", videos=3)
    out = tmp_path / "prep"
    code, stdout, _ = cli(capsys, "prepare", "got10k", "--root", str(root), "--out", str(out), "--workers", "1",
                          "--quiet")
    assert code == 0 and "3 videos, 6 crops written" in stdout
    full = json.loads((out / "train.json").read_text())
    assert len(full) == 3
    code, stdout, _ = cli(capsys, "prepare", "got10k", "--root", str(root), "--out", str(out), "--workers", "1",
                          "--quiet", "--limit", "1")
    assert code == 0 and "1 videos, 0 crops written, 2 already present" in stdout and "(3 videos)" in stdout
    assert json.loads((out / "train.json").read_text()) == full
    assert len(build_source(SourceConfig(kind="crop511", root=str(out / "crop511")))) == 3


def test_limit_run_then_full_run_adds_the_rest(tmp_path):
    root = got10k(tmp_path / "got", videos=3)
    out = tmp_path / "prep"
    assert prepare("got10k", root, out, workers=1, limit=1, progress=False).listed == 1
    summary = prepare("got10k", root, out, workers=1, progress=False)
    assert (summary.videos, summary.written, summary.kept, summary.listed) == (3, 4, 2, 3)
    with pytest.raises(InputError, match="--limit 0: must be at least 1"):
        prepare("got10k", root, out, workers=1, limit=0, progress=False)


# -- finding 9: kind got10k on a folder of another layout -------------------------------------------


def test_got10k_source_in_another_layout_has_no_usable_targets(tmp_path, capsys):
    root = got10k(tmp_path / "sequences", layout="img")  # <seq>/img/*.jpg, as `kind: sequences` reads
    with pytest.raises(InputError, match=r"data source 'got10k' has no usable targets: none of the 2 sequences .*"
                                         r"<root>/<seq>/00000001\.jpg"):
        build_source(SourceConfig(kind="got10k", root=str(root)))
    assert len(build_source(SourceConfig(kind="sequences", root=str(root)))) == 2  # the layout it is
    code, _, err = cli(capsys, "prepare", "got10k", "--root", str(root), "--out", str(tmp_path / "prep"), "--quiet")
    assert code == 2 and "has no usable targets" in error_line(err)


def test_got10k_source_with_some_empty_sequences_builds(tmp_path):
    root = got10k(tmp_path / "got")
    empty = root / "GOT-10k_Train_000003"
    empty.mkdir()
    (empty / "groundtruth.txt").write_text(f"{','.join(map(str, BOX))}\n")
    source = build_source(SourceConfig(kind="got10k", root=str(root)))
    assert len(source) == 3
    assert source.track(2).visible().size == 0  # no frames: no target (the sampler draws another track)
