"""Two ``hift test`` runs writing into one results folder: the cleanup of leftovers that one
does never removes a temporary file that the other is still writing; what a dead writer left
is removed."""

import os
import subprocess
import sys
import threading
import time

from hift.evaluation.experiment import remove_stale_temporaries
from hift.io.atomic import STALE_AFTER_S, _HOST, stale_temporaries, write_text_atomic


def test_cleanup_never_removes_a_write_in_flight(tmp_path):
    result = tmp_path / "seq0.txt"
    failures, stop = [], threading.Event()

    def writer():
        for index in range(400):
            try:
                write_text_atomic(result, f"{index},0,10,10\n" * 50)
            except Exception as error:  # what a removed temporary file does to the rename
                failures.append(error)
        stop.set()

    def cleaner():
        while not stop.is_set():
            remove_stale_temporaries(result)

    threads = [threading.Thread(target=writer), threading.Thread(target=cleaner)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert failures == []
    assert result.read_text().startswith("399,")


def test_only_the_leftovers_of_dead_writers_or_old_ones_are_stale(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    live = tmp_path / f".seq0.{_HOST}-{os.getpid()}-abcdefgh.tmp.txt"
    gone = tmp_path / f".seq0.{_HOST}-{dead}-abcdefgh.tmp.txt"
    other_host_fresh = tmp_path / ".seq0.otherhost-1-abcdefgh.tmp.txt"
    other_host_old = tmp_path / ".seq0_time.otherhost-1-abcdefgh.tmp.txt"
    unnamed_old = tmp_path / ".seq0.abcd_123.tmp.txt"
    for path in (live, gone, other_host_fresh, other_host_old, unnamed_old):
        path.write_text("1,2,3,4\n")
    old = time.time() - STALE_AFTER_S - 60
    for path in (other_host_old, unnamed_old):
        os.utime(path, (old, old))
    assert stale_temporaries(tmp_path) == sorted([gone, other_host_old, unnamed_old])
    removed = remove_stale_temporaries(tmp_path / "seq0.txt")
    assert sorted(removed) == sorted([gone, other_host_old, unnamed_old])
    assert live.exists() and other_host_fresh.exists()


def test_resume_refuses_a_folder_made_with_other_weights_or_params(tmp_path, capsys):
    import cv2
    import numpy as np
    import torch

    from hift.cli.main import main
    from hift.io.checkpoint import save_checkpoint
    from hift.models.hift import build_model

    root = tmp_path / "bench"
    rng = np.random.default_rng(0)
    (root / "seq0" / "img").mkdir(parents=True)
    for index in range(3):
        cv2.imwrite(str(root / "seq0" / "img" / f"{index:04d}.png"), rng.integers(0, 255, (48, 64, 3)).astype(np.uint8))
    (root / "seq0" / "groundtruth.txt").write_text("10,10,20,16\n" * 3)
    weights = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        weights.append(save_checkpoint(tmp_path / f"w{seed}.pt", build_model().eval()))
    base = ["test", "--dataset", "folder", "--root", str(root), "--tracker", "hift", "--results",
            str(tmp_path / "res"), "--device", "cpu", "--quiet"]
    assert main([*base, "--weights", str(weights[0])]) == 0
    capsys.readouterr()
    for extra, needle in (([str(weights[1])], "weights"), ([str(weights[0]), "--param", "penalty_k=0.1"], "param"),
                          ([str(weights[0]), "--backend", "eager"], "backend")):
        code = main([*base, "--resume", "--weights", *extra])
        lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("hift: error:")]
        assert code == 2 and len(lines) == 1 and needle in lines[0] and "--resume" in lines[0], lines
    assert main([*base, "--resume", "--weights", str(weights[0])]) == 0
    assert "1 skipped" in capsys.readouterr().out
