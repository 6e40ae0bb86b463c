"""Pair sampling: shapes, where the box lands, determinism across processes, negatives, corrupt files."""

import json

import cv2
import numpy as np
import pytest
import torch

from hift.config import from_dict
from hift.data.augmentation import pad_values_of
from hift.data.pairs import (
    DataConfig, GlobalBatchSampler, PairSampler, SearchAugmentConfig, TemplateAugmentConfig,
    build_pair_dataset, choose_frames, make_loader, published_sources,
)
from hift.data.sources import SourceConfig, Track
from hift.errors import ConfigError, HiftError, InputError
from hift.tracking.crop import context_size, crop_patch

NO_AUG = dict(shift=0.0, scale=0.0, blur=0.0, flip=0.0, color=0.0)
KEYS = {"template": ((3, 127, 127), np.float32), "search": ((3, 287, 287), np.float32), "bbox": ((4,), np.float32),
        "cls1_label": ((1, 11, 11), np.float32), "cls2_target": ((1, 11, 11), np.float32),
        "loc_target": ((4, 11, 11), np.float32), "loc_weight": ((1, 11, 11), np.float32),
        "negative": ((), np.float32), "skipped": ((), np.int64)}

TARGET = (181.0, 131.0, 50.0, 36.0)  # x, y, w, h: pixels 181..230, 131..166


@pytest.fixture(scope="module")
def target_images(tmp_path_factory):
    """Two photos with one bright green rectangle each, as an image-with-boxes json."""
    root = tmp_path_factory.mktemp("targets")
    rng = np.random.default_rng(0)
    entries = []
    for k in range(2):
        image = (rng.random((300, 420, 3)) * 60).astype(np.uint8)
        x, y, w, h = (int(v) for v in TARGET)
        image[y:y + h, x:x + w] = (0, 255, 0)
        cv2.imwrite(str(root / f"{k}.png"), image)
        entries.append({"file": f"{k}.png", "boxes": [list(TARGET)]})
    (root / "annotations.json").write_text(json.dumps(entries))
    return root


def image_config(root, **overrides):
    cfg = dict(sources=[SourceConfig(kind="image_boxes", annotation=str(root / "annotations.json"))],
               samples_per_epoch=16, negative=0.0)
    cfg.update(overrides)
    return DataConfig(**cfg)


def synthetic_config(**overrides):
    cfg = dict(sources=[SourceConfig(kind="synthetic", seed=1, num_sequences=6, num_frames=20, frame_range=5,
                                     frame_height=96, frame_width=128)], samples_per_epoch=24)
    cfg.update(overrides)
    return DataConfig(**cfg)


def green_extent(chw):
    hwc = chw.transpose(1, 2, 0)
    ys, xs = np.nonzero((hwc[:, :, 1] > 127) & (hwc[:, :, 2] < 127))
    return np.array([xs.min(), ys.min(), xs.max(), ys.max()], dtype=np.float64)


def test_pair_shapes_and_types():
    dataset = build_pair_dataset(synthetic_config())
    assert len(dataset) == 24
    pair = dataset[3]
    assert set(pair) == set(KEYS)
    for key, (shape, dtype) in KEYS.items():
        assert pair[key].shape == shape and pair[key].dtype == dtype, key
    assert 0 <= pair["search"].min() and pair["search"].max() <= 255
    assert pair["bbox"][2] > pair["bbox"][0] and pair["bbox"][3] > pair["bbox"][1]


def test_unaugmented_pair_is_cut_by_the_tracker_crop(target_images):
    cfg = image_config(target_images, template=TemplateAugmentConfig(**NO_AUG), search=SearchAugmentConfig(**NO_AUG))
    dataset = build_pair_dataset(cfg)
    pair = dataset[0]
    photo = int(dataset.sampler.plan(0)[1][0])  # one track per photo
    image = cv2.imread(str(target_images / f"{photo}.png"))
    x, y, w, h = TARGET
    centre = (x + (w - 1) / 2, y + (h - 1) / 2)
    s_z = context_size(w, h)
    pad = pad_values_of(image)
    template = crop_patch(image, centre, 127, round(s_z), pad).transpose(2, 0, 1)
    search = crop_patch(image, centre, 287, round(s_z * 287 / 127), pad).transpose(2, 0, 1)
    np.testing.assert_array_equal(pair["template"], template)
    np.testing.assert_array_equal(pair["search"], search)
    k = 287 / round(s_z * 287 / 127)
    box = pair["bbox"]
    assert box[2] - box[0] == pytest.approx(w * k, abs=1e-3) and box[3] - box[1] == pytest.approx(h * k, abs=1e-3)
    # the tracker's window centre sits 0.5..1.5 px before the target centre: box centre just after 143
    assert 143 < (box[0] + box[2]) / 2 < 143 + 1.5 * k + 1e-3
    np.testing.assert_allclose(green_extent(pair["search"]), box, atol=1.0)


@pytest.mark.parametrize("index", range(6))
def test_augmented_box_lands_on_the_target(target_images, index):
    cfg = image_config(target_images, search=SearchAugmentConfig(blur=0.0), template=TemplateAugmentConfig(),
                       seed=5)
    pair = build_pair_dataset(cfg)[index]
    box = pair["bbox"]
    np.testing.assert_allclose(green_extent(pair["search"]), box, atol=1.0)
    # the positive cells and the circular label sit on the target
    positive = np.argwhere(pair["cls1_label"][0] == 1)
    cells = 16 * positive + 63  # (row, col) -> (y, x)
    assert ((cells[:, 1] >= box[0] - 16) & (cells[:, 1] <= box[2] + 16)).all()
    assert ((cells[:, 0] >= box[1] - 16) & (cells[:, 0] <= box[3] + 16)).all()
    peak = np.unravel_index(np.argmax(pair["cls2_target"][0]), (11, 11))
    assert box[0] - 16 <= 16 * peak[1] + 63 <= box[2] + 16


def test_a_pair_stretch_gives_both_crops_the_same_new_aspect(target_images):
    on = image_config(target_images, template=TemplateAugmentConfig(**NO_AUG), search=SearchAugmentConfig(**NO_AUG),
                      pair_stretch=0.8, samples_per_epoch=40)
    stretched = build_pair_dataset(on)
    own = np.log(TARGET[2] / TARGET[3])
    moves = []
    for index in range(40):
        pair = stretched[index]
        box = pair["bbox"]
        np.testing.assert_allclose(green_extent(pair["search"]), box, atol=1.0)
        search_aspect = np.log((box[2] - box[0]) / (box[3] - box[1]))
        x1, y1, x2, y2 = green_extent(pair["template"])
        template_aspect = np.log((x2 - x1) / (y2 - y1))
        assert template_aspect == pytest.approx(search_aspect, abs=0.08)
        moves.append(search_aspect - own)
    moves = np.array(moves)
    assert np.all(np.abs(moves) <= 0.8 + 0.05)  # a ~ U(-0.8, 0.8) moves the log aspect by -a
    assert moves.min() < -0.4 and moves.max() > 0.4
    with pytest.raises(ConfigError, match="pair_stretch"):
        from hift.training.config import check_train_config, train_config_from_dict

        check_train_config(train_config_from_dict({"data": {"pair_stretch": -0.1}}))


LOOK_ALIKE = (181.0, 91.0, 50.0, 36.0)  # the target's twin, 40 px above it
FAR_LOOK_ALIKE = (1.0, 1.0, 50.0, 36.0)  # so far that the target leaves the label grid


@pytest.mark.parametrize("twin, on_grid", [(LOOK_ALIKE, True), (FAR_LOOK_ALIKE, False)])
def test_a_window_centred_on_a_look_alike_keeps_the_labels_on_the_target(tmp_path, twin, on_grid):
    rng = np.random.default_rng(0)
    image = (rng.random((300, 420, 3)) * 60).astype(np.uint8)
    for x, y, w, h in (TARGET, twin):
        image[int(y):int(y + h), int(x):int(x + w)] = (0, 255, 0)
    cv2.imwrite(str(tmp_path / "twins.png"), image)
    entries = [{"file": "twins.png", "boxes": [list(TARGET), list(twin)], "labels": ["box", "box"]}]
    (tmp_path / "annotations.json").write_text(json.dumps(entries))
    cfg = image_config(tmp_path, template=TemplateAugmentConfig(**NO_AUG), search=SearchAugmentConfig(**NO_AUG),
                       distractor_centre=1.0, samples_per_epoch=2)
    dataset = build_pair_dataset(cfg)
    plan = dataset.sampler.plan(0)[1]
    pair = dataset[int(np.flatnonzero(plan == 0)[0])]  # the pair whose target is TARGET
    k = 287 / round(context_size(TARGET[2], TARGET[3]) * 287 / 127)  # the target's scale, not the twin's
    box = pair["bbox"]
    assert box[2] - box[0] == pytest.approx(TARGET[2] * k, abs=1e-3)
    for axis in (0, 1):  # the window's centre (143 on the crop) is the twin's; the box is on the target
        offset = (TARGET[axis] - twin[axis]) * k
        assert (box[axis] + box[axis + 2]) / 2 == pytest.approx(143 + offset, abs=1.5 * k + 1e-3)
    assert bool(pair["negative"]) is not on_grid
    if on_grid:
        positive = np.argwhere(pair["cls1_label"][0] == 1)
        assert len(positive) and ((16 * positive[:, 1] + 63 >= box[0] - 16) & (16 * positive[:, 1] + 63 <= box[2] + 16)).all()
    else:
        assert not (pair["cls1_label"] == 1).any() and not pair["cls2_target"].any() and not pair["loc_weight"].any()
    plain = build_pair_dataset(image_config(tmp_path, template=TemplateAugmentConfig(**NO_AUG),
                                            search=SearchAugmentConfig(**NO_AUG), samples_per_epoch=2))
    centred = plain[int(np.flatnonzero(plan == 0)[0])]["bbox"]
    assert 143 < (centred[0] + centred[2]) / 2 < 143 + 1.5 * k + 1e-3  # without the option: on the target
    with pytest.raises(ConfigError, match="distractor_centre"):
        from hift.training.config import check_train_config, train_config_from_dict

        check_train_config(train_config_from_dict({"data": {"distractor_centre": 1.5}}))


def test_pairs_are_a_function_of_seed_epoch_index():
    a = build_pair_dataset(synthetic_config())
    b = build_pair_dataset(synthetic_config())
    for item in [(0, 5), (2, 5), (1, 23)]:
        pa, pb = a[item], b[item]
        for key in KEYS:
            np.testing.assert_array_equal(pa[key], pb[key])
    assert not np.array_equal(a[(0, 5)]["search"], a[(1, 5)]["search"])
    a.set_epoch(2)
    np.testing.assert_array_equal(a[5]["search"], b[(2, 5)]["search"])
    c = build_pair_dataset(synthetic_config(seed=9))
    assert not np.array_equal(c[(0, 5)]["search"], b[(0, 5)]["search"])


def test_global_batches_split_across_ranks_and_workers():
    dataset = build_pair_dataset(synthetic_config(samples_per_epoch=20))
    single = list(GlobalBatchSampler(len(dataset), 8, epoch=3))
    assert len(single) == 2  # 20 // 8, the incomplete batch dropped
    ranks = [list(GlobalBatchSampler(len(dataset), 8, rank=r, world_size=2, epoch=3)) for r in range(2)]
    for b, batch in enumerate(single):
        assert ranks[0][b] + ranks[1][b] == batch
    resumed = GlobalBatchSampler(len(dataset), 8, epoch=3, start_batch=1)
    assert list(resumed) == single[1:] and len(resumed) == 1
    with pytest.raises(InputError):
        GlobalBatchSampler(20, 7, world_size=2)
    # DataLoader workers produce the very same global batch as the main process
    torch.manual_seed(0)
    local = next(iter(make_loader(dataset, GlobalBatchSampler(len(dataset), 4, epoch=3), num_workers=0)))
    parts = [next(iter(make_loader(dataset, GlobalBatchSampler(len(dataset), 4, rank=r, world_size=2, epoch=3),
                                   num_workers=2 if r == 0 else 0))) for r in range(2)]
    for key in KEYS:
        torch.testing.assert_close(torch.cat([parts[0][key], parts[1][key]]), local[key], rtol=0, atol=0)
    assert local["search"].shape == (4, 3, 287, 287)


def test_epoch_plan_uses_num_use_per_source(target_images):
    sources = [SourceConfig(kind="synthetic", name="a", seed=1, num_sequences=3, num_frames=4, num_use=5,
                            frame_height=64, frame_width=64),
               SourceConfig(kind="image_boxes", name="b", annotation=str(target_images / "annotations.json"))]
    sampler = build_pair_dataset(DataConfig(sources=sources, samples_per_epoch=0)).sampler
    assert len(sampler) == 7
    src, trk = sampler.plan(0)
    assert (src == 0).sum() == 5 and (src == 1).sum() == 2
    assert set(trk[src == 0]) == {0, 1, 2} and set(trk[src == 1]) == {0, 1}
    assert not np.array_equal(sampler.plan(1)[0], src) or not np.array_equal(sampler.plan(1)[1], trk)
    long = build_pair_dataset(DataConfig(sources=sources, samples_per_epoch=30)).sampler
    src, _ = long.plan(0)
    assert len(src) == 30 and 18 <= (src == 0).sum() <= 24


def test_frame_range_and_visibility():
    boxes = np.tile([1.0, 1.0, 5.0, 5.0], (40, 1))
    boxes[10:20] = np.nan
    track = Track("t", list(range(40)), boxes, np.arange(40) * 2)  # frame numbers 0, 2, 4, ...
    rng = np.random.default_rng(0)
    for _ in range(300):
        t, s = choose_frames(track, 6, rng)
        assert not (10 <= t < 20) and not (10 <= s < 20)
        assert abs(track.frame_ids[t] - track.frame_ids[s]) <= 6


def test_negative_pairs(target_images):
    sources = synthetic_config().sources
    background = build_pair_dataset(synthetic_config(negative=1.0))
    published = build_pair_dataset(synthetic_config(negative=1.0, negative_labels="published"))
    for i in range(4):
        pair = background[i]
        assert pair["negative"] == 1.0
        assert not (pair["cls1_label"] == 1).any() and (pair["cls1_label"] == 0).any()
        assert not pair["loc_weight"].any() and not pair["cls2_target"].any()
        assert (published[i]["cls1_label"] == 1).any() and published[i]["loc_weight"].any()
    mixed = build_pair_dataset(DataConfig(sources=sources, samples_per_epoch=400, negative=0.05))
    rate = np.mean([mixed.sampler.sample(0, i)["negative"] for i in range(0, 400, 2)])
    assert 0.0 < rate < 0.15


def test_rectangle_label_option(target_images):
    cfg = image_config(target_images, cls2_label="rectangle")
    pair = build_pair_dataset(cfg)[1]
    assert set(np.unique(pair["cls2_target"])) == {0.0, 1.0}


def test_corrupt_images_are_skipped_and_counted(tmp_path):
    root = tmp_path / "seqs"
    for seq in ("good", "bad"):
        (root / seq / "img").mkdir(parents=True)
        for k in range(1, 7):
            path = root / seq / "img" / f"{k:06d}.jpg"
            if seq == "bad" and k % 2 == 0:
                path.write_bytes(b"garbage")
            else:
                cv2.imwrite(str(path), np.full((64, 80, 3), 40 * k, np.uint8))
        (root / seq / "groundtruth.txt").write_text("10,10,20,20\n" * 6)
    cfg = DataConfig(sources=[SourceConfig(kind="sequences", root=str(root), frame_range=5)], samples_per_epoch=40)
    dataset = build_pair_dataset(cfg)
    skipped = sum(int(dataset[i]["skipped"]) for i in range(40))
    assert skipped > 0 and skipped == dataset.sampler.skipped
    for k in (2, 4, 6):  # nothing but corrupt frames: a clear error, not a hang or a traceback from cv2
        (root / "good" / "img" / f"{k:06d}.jpg").write_bytes(b"garbage")
    for k in (1, 3, 5):
        for seq in ("good", "bad"):
            (root / seq / "img" / f"{k:06d}.jpg").write_bytes(b"")
    broken = build_pair_dataset(DataConfig(sources=cfg.sources, samples_per_epoch=4, max_tries=5))
    with pytest.raises(HiftError, match="no readable pair after 5 tries"):
        broken[0]


def test_data_config_from_yaml_mapping_is_strict(tmp_path):
    mapping = {"samples_per_epoch": 100, "negative": 0.1, "search": {"shift": 32},
               "sources": [{"kind": "synthetic", "num_sequences": 2, "num_frames": 5}]}
    cfg = from_dict(DataConfig, mapping)
    assert cfg.search.shift == 32.0 and cfg.search.scale == 0.18 and cfg.template.shift == 4.0
    assert isinstance(cfg.sources[0], SourceConfig)
    with pytest.raises(ConfigError, match="shfit"):
        from_dict(DataConfig, {"search": {"shfit": 3}})
    with pytest.raises(ConfigError, match="cls2_label"):
        from_dict(DataConfig, {"cls2_label": "oval"})
    with pytest.raises(InputError, match="no sources"):
        PairSampler(DataConfig(), [])
    names = [s.name for s in published_sources("/data")]
    assert names == ["vid", "coco", "got10k", "ytbb"]
    assert [s.frame_range for s in published_sources()] == [100, 1, 50, 3]


def test_config_guards_and_yaml_file(tmp_path):
    from hift.config import load_yaml

    with pytest.raises(InputError, match="num_use 0"):
        build_pair_dataset(synthetic_config(sources=[SourceConfig(kind="synthetic", num_sequences=2, num_use=0)]))
    with pytest.raises(InputError, match="127/287"):
        build_pair_dataset(synthetic_config(instance_size=255))
    # a YAML data section with paths relative to the YAML file
    (tmp_path / "seqs" / "a" / "img").mkdir(parents=True)
    for k in range(1, 4):
        cv2.imwrite(str(tmp_path / "seqs" / "a" / "img" / f"{k:06d}.jpg"), np.full((60, 80, 3), 50 * k, np.uint8))
    (tmp_path / "seqs" / "a" / "groundtruth.txt").write_text("10,10,20,20\n11,10,20,20\nnan,nan,nan,nan\n")
    (tmp_path / "data.yaml").write_text(
        "samples_per_epoch: 8\nnegative: 0.0\nsources:\n  - {kind: sequences, root: seqs, frame_range: 2}\n")
    cfg = load_yaml(DataConfig, tmp_path / "data.yaml")
    dataset = build_pair_dataset(cfg, base_dir=tmp_path)
    assert len(dataset) == 8 and dataset[0]["search"].shape == (3, 287, 287)


def test_the_pipeline_bench_needs_a_data_folder(tmp_path, capsys):
    from hift.data.pairs import main as pairs_main

    assert pairs_main(["--bench"]) == 2
    assert "--data-root: not given" in capsys.readouterr().err
    assert pairs_main(["--bench", "--data-root", str(tmp_path / "missing")]) == 2
    assert f"--data-root: {tmp_path / 'missing'} is not a folder" in capsys.readouterr().err
