"""The distillation gap without labels (hift.evaluation.agreement): a student equal to its teacher
agrees fully (box IoU 1, score correlation 1, tracking AUC of the reference with itself), a
perturbed one less; the pieces on hand-made cases. Random networks and synthetic clips: no files."""

import numpy as np
import pytest
import torch

from hift.evaluation.agreement import (
    Clip, best_cell_boxes, corner_iou, hift_maps, log_size_ratio, map_correlation, nanotrack_v3_maps, pair_agreement,
    STRETCHES, reference_agreement, size_response, stretch_crops, synthetic_clips, track_clip, tracking_agreement,
)


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """The suite shares two cores."""


def random_teacher(seed=0):
    from hift.models.nanotrack import NanoTrackV3

    torch.manual_seed(seed)
    return NanoTrackV3().eval()


def crops(count=3, seed=1):
    generator = torch.Generator().manual_seed(seed)
    return (torch.rand(count, 3, 127, 127, generator=generator) * 255,
            torch.rand(count, 3, 287, 287, generator=generator) * 255)


def test_a_student_equal_to_its_teacher_agrees_fully_and_a_perturbed_one_less():
    teacher = random_teacher()
    batches = [crops(3, 1), crops(2, 2)]
    same = pair_agreement(nanotrack_v3_maps(teacher), nanotrack_v3_maps(teacher), batches).summary()
    assert same["pairs"] == 5
    assert same["iou_mean"] == pytest.approx(1.0) and same["correlation_mean"] == pytest.approx(1.0)
    assert same["log_width_ratio_mean"] == 0.0 and same["log_height_ratio_mean"] == 0.0

    perturbed = random_teacher()
    with torch.no_grad():
        for name, parameter in perturbed.ban_head.named_parameters():
            parameter.add_(0.5 * parameter.std() * torch.randn_like(parameter))
    other = pair_agreement(nanotrack_v3_maps(perturbed), nanotrack_v3_maps(teacher), batches)
    assert other.correlation.shape == (5,) and np.all(other.correlation < 0.999)
    assert other.summary()["correlation_mean"] < 0.99 and other.summary()["iou_mean"] < 1.0


def test_a_hift_student_gives_maps_on_the_teachers_grid():
    from hift.models.config import ModelConfig
    from hift.models.hift import build_model

    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone="nanotrack_v3_mobilenet", backbone_pretrained=False,
                                    backbone_adjust_channels=96, d_model=64, num_heads=4, feedforward_dim=256,
                                    head_groups=16, modulation_layout="fixed")).eval()
    template, search = crops(2)
    student, teacher = hift_maps(model)(template, search), nanotrack_v3_maps(random_teacher())(template, search)
    for maps in (student, teacher):
        assert maps["score"].shape == (2, 11, 11) and maps["boxes"].shape == (2, 4, 11, 11)
        assert torch.isfinite(maps["score"]).all() and torch.isfinite(maps["boxes"]).all()
    agreement = pair_agreement(hift_maps(model), nanotrack_v3_maps(random_teacher()), [(template, search)])
    assert np.all((agreement.iou >= 0) & (agreement.iou <= 1))
    assert np.all(np.abs(agreement.correlation) <= 1 + 1e-9)


def test_the_pieces_on_hand_made_cases():
    a = torch.tensor([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 1.0, 1.0]])
    b = torch.tensor([[0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0], [5.0, 5.0, 6.0, 6.0]])
    torch.testing.assert_close(corner_iou(a, b), torch.tensor([1.0, 1 / 3, 0.0]))
    narrow_tall = torch.tensor([[0.0, 0.0, 5.0, 20.0], [0.0, 0.0, 0.0, 10.0]])
    ratio = log_size_ratio(narrow_tall, a[:2])
    torch.testing.assert_close(ratio[0], torch.tensor([np.log(0.5), np.log(2.0)], dtype=torch.float64))
    assert torch.isnan(ratio[1, 0]) and ratio[1, 1] == 0.0
    ramp = torch.arange(121.0).reshape(1, 11, 11)
    torch.testing.assert_close(map_correlation(torch.cat([ramp, ramp, torch.ones(1, 11, 11)]),
                                               torch.cat([2 * ramp + 1, -ramp, ramp])),
                               torch.tensor([1.0, -1.0, 0.0], dtype=torch.float64))
    score = torch.zeros(1, 11, 11)
    score[0, 4, 7] = 1.0
    boxes = torch.arange(4 * 121.0).reshape(1, 4, 11, 11)
    torch.testing.assert_close(best_cell_boxes({"score": score, "boxes": boxes}), boxes[:, :, 4, 7])


def bright_rectangle(width=41, height=31, count=2):
    """(count, 3, 287, 287) grey crops with a white rectangle centred on the crop's centre pixel."""
    crops = torch.full((count, 3, 287, 287), 100.0)
    crops[:, :, 143 - height // 2:143 + height // 2 + 1, 143 - width // 2:143 + width // 2 + 1] = 255.0
    return crops


def rectangle_maps(power=1.0):
    """A map function whose every cell holds the bright pixels' extent, each side raised to
    ``power`` relative to 40 pixels (1: the box follows the target, 0: a fixed 40 x 40 box)."""
    def maps(template, search):
        bright = search[:, 0] > 177.5
        columns, rows = bright.any(dim=1).sum(dim=1).float(), bright.any(dim=2).sum(dim=1).float()
        width, height = 40 * (columns / 40) ** power, 40 * (rows / 40) ** power
        box = torch.stack([143 - width / 2, 143 - height / 2, 143 + width / 2, 143 + height / 2], dim=1)
        return {"score": torch.ones(len(search), 11, 11), "boxes": box[:, :, None, None].expand(-1, 4, 11, 11)}

    return maps


def test_stretching_a_crop_scales_what_it_shows_about_its_centre_and_pads_with_its_mean():
    crops = bright_rectangle()
    torch.testing.assert_close(stretch_crops(crops, 1.0, 1.0), crops)
    wider = stretch_crops(crops, 1.25, 1.0)[0, 0] > 177.5
    assert int(wider.any(dim=0).sum()) in (51, 52)  # 41 x 1.25
    assert int(wider.any(dim=1).sum()) == 31
    assert bool(wider[143, 143]) and not bool(wider[143, 143 + 27])
    flat = torch.full((1, 3, 287, 287), 42.0)
    torch.testing.assert_close(stretch_crops(flat, 0.8, 1.25), flat)


def test_the_size_response_is_one_for_a_box_that_follows_the_target_and_zero_for_a_fixed_one():
    batches = [(torch.zeros(2, 3, 127, 127), bright_rectangle())]
    follows = size_response(rectangle_maps(1.0), batches)
    assert follows["width_follows_x"] == pytest.approx(1.0, abs=0.05)
    assert follows["height_follows_y"] == pytest.approx(1.0, abs=0.05)
    assert follows["height_follows_x"] == pytest.approx(0.0, abs=1e-9)
    assert follows["width_follows_y"] == pytest.approx(0.0, abs=1e-9)
    half = size_response(rectangle_maps(0.5), batches)
    assert half["width_follows_x"] == pytest.approx(0.5, abs=0.03)
    fixed = size_response(rectangle_maps(0.0), batches)
    assert all(value == pytest.approx(0.0, abs=1e-9) for value in fixed.values())
    with pytest.raises(Exception, match="no pairs"):
        size_response(rectangle_maps(), [])


def test_the_size_response_passes_the_unstretched_crop_through_the_network_once_per_batch():
    calls = []
    maps = rectangle_maps(1.0)

    def counted(template, search):
        calls.append(search.shape[0])
        return maps(template, search)

    size_response(counted, [(torch.zeros(2, 3, 127, 127), bright_rectangle())] * 3)
    assert len(calls) == 3 * (2 * len(STRETCHES) - 1)


class ReplayTracker:
    """Returns the given boxes frame after frame (a stand-in with a known answer)."""

    def __init__(self, boxes):
        self.boxes = [tuple(b) for b in boxes]

    def init(self, frame, box):
        self.index = 0

    def update(self, frame):
        self.index += 1
        return self.boxes[self.index], 1.0


def test_tracking_against_the_teachers_boxes():
    clip = synthetic_clips(count=1, num_frames=12)[0]
    assert isinstance(clip, Clip) and len(clip.frames) == 12
    teacher = np.array([[10.0 + t, 20.0, 30.0, 40.0] for t in range(12)])
    teacher[0] = clip.first_box
    reference = {clip.name: track_clip(ReplayTracker(teacher), clip)}
    np.testing.assert_allclose(reference[clip.name], teacher)
    itself = tracking_agreement(lambda: ReplayTracker(teacher), reference, [clip])[clip.name]
    assert itself == pytest.approx(reference_agreement(teacher, teacher)) and itself > 0.9
    drifting = teacher.copy()
    drifting[6:, 0] += 25.0  # half the frames 25 px off a 30 px wide box
    lower = tracking_agreement(lambda: ReplayTracker(drifting), reference, [clip])[clip.name]
    assert lower < itself - 0.3


def test_a_teacher_cache_runs_the_teacher_once_for_several_students_and_agrees_with_no_cache():
    teacher = nanotrack_v3_maps(random_teacher())
    calls = []

    def counted(template, search):
        calls.append(len(template))
        return teacher(template, search)

    batches = [crops(3, 1), crops(2, 2)]
    cache = []
    first = pair_agreement(nanotrack_v3_maps(random_teacher(5)), counted, batches, cache)
    second = pair_agreement(nanotrack_v3_maps(random_teacher(6)), counted, batches, cache)
    assert calls == [3, 2] and len(cache) == 2
    uncached = pair_agreement(nanotrack_v3_maps(random_teacher(6)), teacher, batches)
    np.testing.assert_array_equal(second.iou, uncached.iou)
    np.testing.assert_array_equal(second.correlation, uncached.correlation)
    assert not np.array_equal(first.correlation, second.correlation)
