"""``--device cuda`` for track, test and bench, run where CUDA is present (skipped otherwise)."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import shared_path

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none here)")


def _clip(tmp_path, frames=6):
    import cv2

    sequence = np.load(shared_path("reference", "sequence.npz"))
    (tmp_path / "frames").mkdir()  # the boxes go beside the frame folder: nothing is written into an input
    for index, frame in enumerate(sequence["frames"][:frames]):
        cv2.imwrite(str(tmp_path / "frames" / f"{index:04d}.png"), frame)
    x, y, w, h = sequence["groundtruth"][0]
    return f"{x},{y},{w},{h}"


@pytest.mark.parametrize("backend", ["eager", "fused"])
def test_track_on_cuda_gives_the_cpu_boxes(tmp_path, backend):
    init = _clip(tmp_path)
    boxes = {}
    for device in ("cpu", "cuda"):
        out = tmp_path / f"{device}.txt"
        proc = subprocess.run([sys.executable, "-m", "hift", "track", str(tmp_path / "frames"), "--init", init,
                               "--device", device, "--backend", backend, "--boxes", str(out)], capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        boxes[device] = np.loadtxt(out, delimiter=",")
    np.testing.assert_allclose(boxes["cuda"], boxes["cpu"], atol=0.05)


def test_test_command_on_cuda(tmp_path):
    from hift.data.synthetic import make_sequence, write_sequence

    write_sequence(tmp_path / "bench" / "clip", *make_sequence(seed=1, num_frames=5))
    proc = subprocess.run([sys.executable, "-m", "hift", "test", "--dataset", "folder", "--root", str(tmp_path / "bench"),
                           "--tracker", "hift", "--results", str(tmp_path / "r"), "--device", "cuda", "--quiet"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert len((tmp_path / "r" / "folder" / "hift" / "clip.txt").read_text().splitlines()) == 5


def test_bench_on_cuda_writes_the_device(tmp_path):
    out = tmp_path / "b.json"
    proc = subprocess.run([sys.executable, "-m", "hift", "bench", "--device", "cuda", "--frames", "4", "--repeats", "1",
                           "--compare", "eager", "--quiet", "--json", str(out)], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    assert result["device"].startswith("cuda") and result["machine"]["cuda_device"]
