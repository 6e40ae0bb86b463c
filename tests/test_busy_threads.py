"""OpenVINO's threads beside busy programs: free cores read from /proc/stat (idle, iowait and niced
time free; this process's own time free), the inference threads no more than the free cores, at
least one, and never pinned (hift.deploy.cpu_load, hift.deploy.openvino.compile_settings). Fake
/proc/stat texts here; no timing."""

import pytest

from hift.deploy import cpu_load
from hift.errors import HiftError
from hift.deploy.openvino import compile_settings


def _stat(per_cpu):
    """A /proc/stat text with one line per CPU: {cpu: (user, nice, system, idle, iowait, steal)}."""
    lines = ["cpu  0 0 0 0 0 0 0 0 0 0"]
    for cpu, (user, nice, system, idle, iowait, steal) in per_cpu.items():
        lines.append(f"cpu{cpu} {user} {nice} {system} {idle} {iowait} 0 0 {steal} 0 0")
    return "\n".join(lines + ["intr 1 2 3", "procs_running 3"]) + "\n"


def _reader(*texts):
    texts = list(texts)
    return lambda: texts.pop(0)


def _free(before, after, own=(0.0, 0.0), cpus=None):
    own = list(own)
    return cpu_load.free_cores(window_s=0.0, read_stat=_reader(_stat(before), _stat(after)), sleep=lambda s: None,
                           own_seconds=lambda: own.pop(0), cpus=cpus)


def test_cpu_ticks_count_idle_iowait_and_niced_time_as_free():
    free, total = cpu_load.cpu_ticks(_stat({0: (10, 20, 5, 30, 2, 3), 1: (1, 0, 0, 0, 0, 0)}))
    assert free == {0: 52, 1: 0} and total == {0: 70, 1: 1}
    free, total = cpu_load.cpu_ticks(_stat({0: (10, 20, 5, 30, 2, 3), 1: (1, 0, 0, 0, 0, 0)}), cpus={1})
    assert free == {1: 0} and total == {1: 1}


def test_free_cores_of_a_quiet_a_busy_and_a_background_loaded_machine():
    start = {0: (100, 0, 0, 100, 0, 0), 1: (100, 0, 0, 100, 0, 0)}
    # quiet: both cores idle over the window
    assert _free(start, {0: (100, 0, 0, 112, 0, 0), 1: (101, 0, 0, 111, 0, 0)}) == pytest.approx(2 * 23 / 24)
    # two busy programs at nice 0: no core free
    assert _free(start, {0: (112, 0, 0, 100, 0, 0), 1: (110, 0, 2, 100, 0, 0)}) == pytest.approx(0.0)
    # a nice-19 training run on one core: it gives the core away, so it counts as free
    assert _free(start, {0: (100, 12, 0, 100, 0, 0), 1: (100, 0, 0, 112, 0, 0)}) == pytest.approx(2.0)
    # one busy program, and steal time of the hypervisor: one core free
    assert _free(start, {0: (112, 0, 0, 100, 0, 0), 1: (100, 0, 0, 106, 0, 6)}) == pytest.approx(0.5)
    # only the cores this process may use are counted
    assert _free(start, {0: (112, 0, 0, 100, 0, 0), 1: (100, 0, 0, 112, 0, 0)}, cpus={1}) == pytest.approx(1.0)


def test_this_process_own_work_counts_as_free(monkeypatch):
    monkeypatch.setattr(cpu_load, "_ticks_per_second", lambda: 100.0)
    monkeypatch.setattr(cpu_load, "_nice_level", lambda: 0)
    start = {0: (100, 0, 0, 100, 0, 0), 1: (100, 0, 0, 100, 0, 0)}
    # our own frame reader thread took 0.12 s = 12 ticks of core 0: that core is ours to use
    after = {0: (112, 0, 0, 100, 0, 0), 1: (100, 0, 0, 112, 0, 0)}
    assert _free(start, after, own=(1.0, 1.12)) == pytest.approx(2.0)
    # a niced process's own time is already in the nice column: not counted twice
    monkeypatch.setattr(cpu_load, "_nice_level", lambda: 10)
    after = {0: (100, 12, 0, 100, 0, 0), 1: (100, 0, 0, 112, 0, 0)}
    assert _free(start, after, own=(1.0, 1.12)) == pytest.approx(2.0)


def test_free_cores_is_unknown_where_proc_stat_cannot_be_read():
    def unreadable():
        raise OSError("no /proc")

    assert cpu_load.free_cores(window_s=0.0, read_stat=unreadable, sleep=lambda s: None) is None
    assert _free({}, {}) is None


def test_one_reading_serves_the_backends_of_a_start_up_and_a_later_one_reads_again(monkeypatch):
    monkeypatch.setattr(cpu_load, "_last_reading", None)
    readings, now = iter([1.0, 2.0]), [100.0]
    measured = []

    def measure():
        measured.append(now[0])
        return next(readings)

    clock = lambda: now[0]  # noqa: E731
    assert cpu_load.recent_free_cores(measure=measure, clock=clock) == 1.0
    now[0] += cpu_load.FREE_CORES_REUSE_S - 1  # auto's candidate, then the chosen backend
    assert cpu_load.recent_free_cores(measure=measure, clock=clock) == 1.0
    now[0] += 2  # a backend built later
    assert cpu_load.recent_free_cores(measure=measure, clock=clock) == 2.0
    assert measured == [100.0, 100.0 + cpu_load.FREE_CORES_REUSE_S + 1]


@pytest.mark.parametrize("threads, free, expected", [
    (2, None, 2), (2, 2.0, 2), (2, 1.6, 2), (2, 1.4, 1), (2, 1.0, 1), (2, 0.0, 1),
    (4, 4.0, 4), (4, 2.7, 3), (4, 0.2, 1), (1, 0.0, 1), (8, 16.0, 8),
])
def test_inference_threads_are_the_free_cores_at_most_the_ones_asked(threads, free, expected):
    assert cpu_load.threads_beside_load(threads, free) == expected
    settings = compile_settings(threads, free)
    assert settings["INFERENCE_NUM_THREADS"] == expected


def test_compile_settings_never_pin_threads_and_keep_latency_and_float32():
    for free in (None, 0.0, 2.0):
        settings = compile_settings(2, free)
        assert settings["ENABLE_CPU_PINNING"] is False
        assert settings["PERFORMANCE_HINT"] == "LATENCY" and settings["INFERENCE_PRECISION_HINT"] == "f32"


def test_the_openvino_backend_compiles_with_the_free_cores_it_finds(monkeypatch, tmp_path):
    pytest.importorskip("openvino")
    import hift.deploy.openvino as openvino_backend

    seen = []
    monkeypatch.setattr(openvino_backend, "recent_free_cores", lambda: 0.3)
    original = openvino_backend.compile_settings

    def recording(threads=None, free=None):
        seen.append((threads, free))
        return original(threads, free)

    monkeypatch.setattr(openvino_backend, "compile_settings", recording)
    with pytest.raises(HiftError):
        openvino_backend.OpenVinoBackend(tmp_path / "missing_template.onnx", tmp_path / "missing_search.onnx",
                                         threads=2, cache=False)
    assert seen == [(2, 0.3)]


def _allowed_cores_of_threads():
    """{Cpus_allowed_list of each of this process's threads} now (Linux /proc)."""
    import glob

    seen = set()
    for path in glob.glob("/proc/self/task/*/status"):
        try:
            seen.update(line.split(":", 1)[1].strip() for line in open(path) if line.startswith("Cpus_allowed_list"))
        except OSError:  # a thread that ended meanwhile
            pass
    return seen


def test_openvino_threads_may_run_on_every_allowed_core_while_inferring(tmp_path, monkeypatch):
    """OpenVINO's default pins each inference thread to one core while it infers; compiled with
    compile_settings no thread is narrowed (sampled from /proc while the search graph runs)."""
    import os
    import threading

    import numpy as np
    import torch

    pytest.importorskip("openvino")
    if not os.path.exists("/proc/self/task") or len(os.sched_getaffinity(0)) < 2:
        pytest.skip("needs Linux /proc and two usable cores")
    from hift.deploy.openvino import make_openvino_backend
    from hift.models.hift import build_model

    import hift.deploy.openvino as openvino_backend

    monkeypatch.setenv("HIFT_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(openvino_backend, "recent_free_cores", lambda: None)  # two threads, however busy the machine
    torch.manual_seed(0)
    backend = make_openvino_backend(build_model().eval(), threads=2)
    rng = np.random.default_rng(0)
    backend.set_template(backend.template(rng.integers(0, 256, (127, 127, 3), dtype=np.uint8)))
    search = rng.integers(0, 256, (287, 287, 3), dtype=np.uint8)
    before = _allowed_cores_of_threads()
    seen, done = set(), threading.Event()

    def watch():
        while not done.is_set():
            seen.update(_allowed_cores_of_threads())

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        for _ in range(10):
            backend.predict(search)
    finally:
        done.set()
        watcher.join()
    assert len(before) == 1 and seen == before, (before, seen)
