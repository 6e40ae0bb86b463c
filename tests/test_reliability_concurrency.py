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
