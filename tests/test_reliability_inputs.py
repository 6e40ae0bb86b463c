"""Input errors that must be one clear line with exit code 2 (not "unexpected ..." with exit 1,
not a silent run): a sub-pixel --init box, training values no run can use, NaN weights, a
``folder`` sequence whose ground truth is shorter than its frames."""

import cv2
import numpy as np
import pytest
import torch

from hift.cli.main import main
from hift.io.checkpoint import save_checkpoint
from hift.models.hift import build_model


@pytest.fixture(scope="module")
def model(random_model):
    return random_model


@pytest.fixture(scope="module")
def checkpoint(random_checkpoint):
    return random_checkpoint


def _frames(folder, count=3):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    for index in range(count):
        cv2.imwrite(str(folder / f"{index:04d}.png"), rng.integers(0, 255, (48, 64, 3)).astype(np.uint8))
    return folder


def _cli(capsys, *args):
    code = main([*map(str, args)])
    captured = capsys.readouterr()
    errors = [line for line in captured.err.splitlines() if line.startswith("hift: error:")]
    return code, errors


def test_a_sub_pixel_init_box_is_an_input_error(tmp_path, checkpoint, capsys):
    folder = _frames(tmp_path / "f")
    code, errors = _cli(capsys, "track", folder, "--init", "10,10,0.0001,0.0001", "--weights", checkpoint,
                        "--device", "cpu", "--quiet")
    assert code == 2 and len(errors) == 1 and "--init" in errors[0] and "1x1" in errors[0], errors


@pytest.mark.parametrize("setting,needle", [
    ("schedule.start_lr=-1", "schedule.start_lr must be positive"),
    ("num_workers=-1", "num_workers must not be negative"),
    ("schedule.start_lr=.nan", "schedule.start_lr is nan"),
    ("optimizer.grad_clip=.inf", "optimizer.grad_clip is inf"),
    ("checkpoint.every_steps=-1", "checkpoint.every_steps must not be negative"),
    ("validation.frames=0", "validation.frames must be at least 2"),
])
def test_training_values_no_run_can_use_are_refused_before_training(setting, needle, tmp_path, capsys):
    out = tmp_path / "run"
    code, errors = _cli(capsys, "train", "--config", "cpu_smoke", "--out", out, "--set", setting,
                        "--max-steps", "1", "--no-progress")
    assert code == 2 and len(errors) == 1 and needle in errors[0], errors
    assert not out.exists()


@pytest.mark.parametrize("backend", ["eager", "fused"])
def test_a_checkpoint_with_nan_weights_is_refused_naming_the_tensor(backend, model, tmp_path, capsys):
    broken = build_model().eval()
    broken.load_state_dict(model.state_dict())
    name = next(k for k, v in broken.state_dict().items() if v.is_floating_point() and v.ndim == 4)
    with torch.no_grad():
        broken.state_dict()[name].view(-1)[3] = float("nan")
    path = save_checkpoint(tmp_path / "nan.pt", broken)
    folder = _frames(tmp_path / "f")
    code, errors = _cli(capsys, "track", folder, "--init", "10,10,20,16", "--weights", path, "--device", "cpu",
                        "--backend", backend, "--quiet")
    assert code == 2 and len(errors) == 1, errors
    assert str(path) in errors[0] and repr(name) in errors[0] and "non-finite" in errors[0]


def test_a_folder_sequence_with_fewer_ground_truth_rows_than_frames_is_an_input_error(tmp_path, capsys):
    root = tmp_path / "bench"
    _frames(root / "seq0" / "img", count=5)
    (root / "seq0" / "groundtruth.txt").write_text("10,10,20,16\n" * 3)
    code, errors = _cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "csrt",
                        "--results", tmp_path / "results")
    assert code == 2 and len(errors) == 1, errors
    assert "5 frames" in errors[0] and "3 rows" in errors[0]


class _Payload:
    """A pickle that runs code when unpickled: it would create ``marker``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _code_carrying_checkpoint(model, path, marker):
    from hift.io.checkpoint import checkpoint_dict

    torch.save({**checkpoint_dict(model), "kind": "hift-training-state", "extra": _Payload(marker)}, path)
    return path


def _refused(errors, path):
    assert len(errors) == 1, errors
    assert str(path) in errors[0] and "Python objects" in errors[0] and "refused" in errors[0], errors


def test_a_code_carrying_checkpoint_is_refused_by_hift_track_without_running(model, tmp_path, capsys):
    marker = tmp_path / "ran"
    path = _code_carrying_checkpoint(model, tmp_path / "evil.pt", marker)
    folder = _frames(tmp_path / "f")
    code, errors = _cli(capsys, "track", folder, "--init", "10,10,20,16", "--weights", path, "--device", "cpu",
                        "--quiet")
    assert code == 2 and not marker.exists()
    _refused(errors, path)


def test_a_code_carrying_checkpoint_is_refused_by_hift_train_resume_without_running(model, tmp_path, capsys):
    from hift.training.config import config_to_yaml, load_train_config

    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    overrides = ["batch_size=2", "data.samples_per_epoch=4", "validation.enabled=false", f"out_dir={out}"]
    (out / "config.yaml").write_text(config_to_yaml(load_train_config("cpu_smoke", overrides)))
    marker = tmp_path / "ran"
    path = _code_carrying_checkpoint(model, out / "checkpoints" / "latest.pt", marker)
    code, errors = _cli(capsys, "train", "--out", out, "--resume", "--threads", "1", "--no-progress")
    assert code == 2 and not marker.exists()
    _refused(errors, path)
