"""Bad input and interruption for ``hift test``, ``hift eval``, ``hift demo``, ``hift export`` and
``hift bench`` (issue "Reliability"): one-line errors with exit code 2 (input) or 1 (runtime),
tolerant result files, NaN and empty ground truth, and Ctrl-C / kill / kill -9 during ``hift test``
with ``--resume`` finishing the run exactly as an uninterrupted one."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from conftest import HeldRun
from hift.cli.main import main
from hift.errors import HiftError, InputError
from hift.evaluation import conventions as conv
from hift.io.checkpoint import save_checkpoint
from hift.models.hift import build_model

REPO = Path(__file__).resolve().parents[1]


def make_benchmark(root: Path, n_sequences=2, n_frames=6, size=(48, 64), seed=0):
    """A ``folder`` benchmark: a bright box drifting over a textured background, with its ground truth."""
    rng = np.random.default_rng(seed)
    height, width = size
    background = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    gts = {}
    side_w, side_h = max(8, width // 6), max(8, height // 6)
    for s in range(n_sequences):
        name = f"seq{s}"
        (root / name / "img").mkdir(parents=True, exist_ok=True)
        rows = []
        for i in range(n_frames):
            x = 4 + (2 * i + 3 * s) % max(1, width - side_w - 8)
            y = 4 + (i + s) % max(1, height - side_h - 8)
            frame = background.copy()
            frame[y:y + side_h, x:x + side_w] = (30, 200, 230)
            cv2.imwrite(str(root / name / "img" / f"{i + 1:04d}.jpg"), frame)
            rows.append([x, y, side_w, side_h])
        gts[name] = np.array(rows, dtype=np.float64)
        write_gt(root / name / "groundtruth.txt", gts[name])
    return gts


def write_gt(path: Path, rows) -> None:
    path.write_text("".join(",".join(f"{v:g}" for v in row) + "\n" for row in rows))


def cli(capsys, *args):
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def one_line_error(lines, *needles):
    """Exactly one ``hift: error:`` line, no traceback, holding every needle."""
    errors = [line for line in lines if line.startswith("hift: error:")]
    assert len(errors) == 1, lines
    assert not any("Traceback" in line for line in lines), lines
    for needle in needles:
        assert str(needle) in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt", build_model())


@pytest.fixture
def bench(tmp_path):
    root = tmp_path / "bench"
    return root, make_benchmark(root)


# --- usage and input errors: exit 2, one line naming what and where ----------------------------

@pytest.mark.parametrize("command", ["test", "eval"])
@pytest.mark.parametrize("case", ["missing", "empty", "file", "dataset", "layout_dtb70", "layout_uav123",
                                  "sequence", "known_sequence"])
def test_benchmark_input_errors_exit_2(command, case, bench, tmp_path, capsys):
    root, _ = bench
    dataset, sequences = "folder", []
    if case == "missing":
        root, needles = tmp_path / "nowhere", ["no such folder", tmp_path / "nowhere"]
    elif case == "empty":
        root = tmp_path / "empty"
        root.mkdir()
        needles = ["no sequences found; expected", f"{root}/<seq>/img/*"]
    elif case == "file":
        root = tmp_path / "file.txt"
        root.write_text("x")
        needles = [root, "is not a folder"]
    elif case == "dataset":
        dataset, needles = "UAV124", ["unknown dataset 'UAV124'", "UAV123"]
    elif case == "layout_dtb70":  # our folder layout is not DTB70's: say what was expected where
        dataset, needles = "DTB70", ["DTB70: no sequences found; expected", f"{root}/<Seq>/groundtruth_rect.txt"]
    elif case == "layout_uav123":
        dataset, needles = "UAV123", ["UAV123: no annotation files found; expected", f"{root}/anno/UAV123/<seq>.txt"]
    elif case == "sequence":
        sequences, needles = ["--sequences", "seq0,nosuch"], ["sequence 'nosuch' not found under", root]
    else:  # a name that the benchmark itself does not have (DTB70 knows its 70 names)
        write_gt(tmp_path / "Gull2.txt", [[1, 2, 3, 4]])
        root, dataset = tmp_path, "DTB70"
        sequences, needles = ["--sequences", "Gull3"], ["DTB70: no sequence 'Gull3' in this benchmark"]
        if command == "test":  # frames are needed, and an annotation-only folder has none
            sequences, needles = ["--sequences", "Gull2"], ["holds only annotations; frames are expected in"]
    args = ["--dataset", dataset, "--root", root, "--results", tmp_path / "res", *sequences]
    args = ["test", *args, "--tracker", "kcf", "--quiet"] if command == "test" else ["eval", *args]
    code, _, lines = cli(capsys, *args)
    assert code == 2
    one_line_error(lines, *needles)


def test_test_input_errors_exit_2(bench, tmp_path, capsys, checkpoint):
    root, _ = bench
    base = ["test", "--dataset", "folder", "--root", root, "--results", tmp_path / "res", "--quiet"]
    # a sequence whose frame folder is empty
    for path in (root / "seq1" / "img").iterdir():
        path.unlink()
    code, _, lines = cli(capsys, *base, "--tracker", "kcf")
    assert code == 2
    one_line_error(lines, "seq1", root / "seq1" / "img", "holds 0 frames, the ground truth has 6")
    assert not (tmp_path / "res").exists()  # checked before anything ran
    base += ["--sequences", "seq0"]
    cases = [
        (["--tracker", "hift", "--weights", tmp_path / "none.pt"], [tmp_path / "none.pt", "no such checkpoint"]),
        (["--tracker", "hift", "--weights", root / "seq0" / "groundtruth.txt"], ["groundtruth.txt: is a text file, not a PyTorch checkpoint"]),
        (["--tracker", "kcf", "--weights", checkpoint], ["--weights is for --tracker hift"]),
        (["--tracker", "kcf", "--threads", "0"], ["--threads must be at least 1"]),
        (["--tracker", "nano", "--nano-backbone", tmp_path / "b.onnx", "--nano-head", tmp_path / "h.onnx"],
         ["nano: no ONNX file", tmp_path / "b.onnx"]),
        (["--tracker", "kcf", "--results", root / "seq0" / "groundtruth.txt"], ["cannot create the output folder"]),
        (["--tracker", "hift", "--weights", checkpoint, "--device", "tpu"], ["unknown device 'tpu'"]),
    ]
    for extra, needles in cases:
        code, _, lines = cli(capsys, *base, *extra)
        assert code == 2, extra
        one_line_error(lines, *needles)
    with pytest.raises(SystemExit) as exit_info:  # argparse: usage line and exit 2
        main([str(a) for a in base] + ["--tracker", "siamrpn"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'siamrpn'" in capsys.readouterr().err


def test_eval_input_errors_exit_2(bench, tmp_path, capsys):
    root, gts = bench
    results = tmp_path / "res"
    base = ["eval", "--dataset", "folder", "--root", root]
    code, _, lines = cli(capsys, *base, "--results", tmp_path / "none")
    assert code == 2
    one_line_error(lines, "no results folder", tmp_path / "none" / "folder")
    (results / "folder").mkdir(parents=True)
    code, _, lines = cli(capsys, *base, "--results", results)
    assert code == 2
    one_line_error(lines, "no tracker folders", results / "folder")
    (results / "folder" / "t").mkdir()
    write_gt(results / "folder" / "t" / "seq0.txt", gts["seq0"])
    code, _, lines = cli(capsys, *base, "--results", results)
    assert code == 2
    one_line_error(lines, "t: no result for sequence seq1", results / "folder" / "t" / "seq1.txt")
    code, _, lines = cli(capsys, *base, "--results", results, "--trackers", "other")
    assert code == 2
    one_line_error(lines, "other: no results folder", results / "folder" / "other")
    code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--dataset", "DTB70", "--root", root, "--root", root,
                         "--root", root, "--results", results)
    assert code == 2
    one_line_error(lines, "give one --root per --dataset (2) or a single --root, not 3")
    # outputs that cannot be written: exit 2 naming the path, before anything is scored
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder")
    for option, target, needle in (("--json", blocker / "r.json", "is not a folder"),
                                   ("--json", results, "is a folder, not a file"),
                                   ("--plots", blocker / "plots", "cannot create the output folder")):
        code, out, lines = cli(capsys, *base, "--results", results, "--sequences", "seq0", option, target)
        assert code == 2 and "Success AUC" not in out
        one_line_error(lines, needle)


def test_debug_shows_the_traceback(tmp_path):
    for args in (["test", "--dataset", "folder", "--root", tmp_path / "x", "--tracker", "kcf", "--results", tmp_path],
                 ["eval", "--dataset", "nosuch", "--root", tmp_path, "--results", tmp_path],
                 ["demo", "--source", tmp_path / "x", "--weights", tmp_path / "w.pt"],
                 ["export", tmp_path / "out", "--weights", tmp_path / "w.pt"]):
        with pytest.raises(InputError):
            main([str(a) for a in args] + ["--debug"])


# --- result files through hift eval ------------------------------------------------------------

def _eval_json(capsys, root, results, tracker, *extra):
    import json

    path = results / f"{tracker}.json"
    code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results,
                         "--trackers", tracker, "--json", path, *extra)
    assert code == 0, lines
    return json.loads(path.read_text())["trackers"][tracker], [l for l in lines if l.startswith("hift: warning:")]


def test_result_files_of_other_toolkits_through_eval(bench, tmp_path, capsys):
    """Tabs/spaces accepted silently; NaN and a wrong number of lines accepted with a warning naming
    the file; garbage is an error naming file:line. Scores equal those of the equivalent clean file."""
    root, gts = bench
    results = tmp_path / "res"
    rng = np.random.default_rng(3)
    predicted = {name: gt + rng.normal(0, 2, gt.shape) * [1, 1, 0.5, 0.5] for name, gt in gts.items()}

    def write(tracker, name, text):
        path = results / "folder" / tracker / f"{name}.txt"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        return path

    def lines_of(boxes, sep=","):
        return "".join(sep.join(f"{v:.4f}" if np.isfinite(v) else "nan" for v in row) + "\n" for row in boxes)

    for name, boxes in predicted.items():
        write("clean", name, lines_of(boxes))
        write("tabs", name, lines_of(boxes, "\t"))
        write("spaces", name, lines_of(boxes, " ").replace(" ", "  ") + "\n\n")
    clean, warnings = _eval_json(capsys, root, results, "clean")
    assert warnings == []
    for tracker in ("tabs", "spaces"):
        scores, warnings = _eval_json(capsys, root, results, tracker)
        assert warnings == [] and scores["success_auc"] == clean["success_auc"]
        assert scores["precision_20"] == clean["precision_20"]

    # NaN line: a warning naming file:line, scored as a failed frame (the same as a far-away box)
    nan_boxes, far_boxes = predicted["seq0"].copy(), predicted["seq0"].copy()
    nan_boxes[2], far_boxes[2] = np.nan, [1e4, 1e4, 5, 5]
    nan_path = write("nan", "seq0", lines_of(nan_boxes))
    write("nan", "seq1", lines_of(predicted["seq1"]))
    write("far", "seq0", lines_of(far_boxes))
    write("far", "seq1", lines_of(predicted["seq1"]))
    nan_scores, warnings = _eval_json(capsys, root, results, "nan")
    assert len(warnings) == 1 and f"{nan_path}:3: 1 line(s) with NaN values" in warnings[0]
    far_scores, _ = _eval_json(capsys, root, results, "far")
    assert nan_scores["success_auc"] == pytest.approx(far_scores["success_auc"])
    assert nan_scores["success_auc"] < clean["success_auc"]
    assert nan_scores["precision_20"] == pytest.approx(far_scores["precision_20"])

    # too short (an unfinished run) and too long: a warning; missing frames fail, extra lines are ignored
    short_path = write("short", "seq0", lines_of(predicted["seq0"][:4]))
    long_path = write("short", "seq1", lines_of(np.vstack([predicted["seq1"], [[1, 2, 3, 4]] * 2])))  # 8 lines
    padded = predicted["seq0"].copy()
    padded[4:] = np.nan
    write("padded", "seq0", lines_of(padded))
    write("padded", "seq1", lines_of(predicted["seq1"]))
    short_scores, warnings = _eval_json(capsys, root, results, "short")
    assert any(f"{short_path}: 4 boxes for 6 ground-truth frames; the missing 2 scored as failed" in w for w in warnings)
    assert any(f"{long_path}: 8 boxes for 6 ground-truth frames; lines after 6 ignored" in w for w in warnings)
    padded_scores, _ = _eval_json(capsys, root, results, "padded")
    assert short_scores["success_auc"] == pytest.approx(padded_scores["success_auc"])
    assert short_scores["precision_20"] == pytest.approx(padded_scores["precision_20"])

    # garbage: exit 2 naming file:line
    for text, where in (("1,2,3,4\n1,2,3,4\nx,y,w,h\n", ":3: not a number"), ("1,2,3,4\n5,6,7\n", ":2: expected 4 numbers"),
                        ("1,2,3,4\n\n5,6,7,8\n", ":2: blank line"), ("", ": no boxes")):
        bad = write("garbage", "seq0", text)
        write("garbage", "seq1", lines_of(predicted["seq1"]))
        code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results,
                             "--trackers", "garbage")
        assert code == 2
        one_line_error(lines, f"{bad}{where}")


# --- ground truth with NaN rows, a NaN first row, zero-size boxes --------------------------------

def test_nan_and_zero_size_ground_truth(bench, tmp_path, capsys):
    root, gts = bench
    results = tmp_path / "res"
    gt = gts["seq0"].copy()
    gt[2] = np.nan           # target absent
    gt[3] = [0, 0, 0, 0]     # zero-size box, as UAV123/DTB70 annotations have
    gt[4, 2] = -1            # negative width
    write_gt(root / "seq0" / "groundtruth.txt", gt)
    code, out, lines = cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf",
                           "--results", results, "--quiet")
    assert code == 0, lines
    assert "2 sequences run" in out and not [l for l in lines if "warning" in l]  # NaN GT is normal: no warning
    result = np.loadtxt(results / "folder" / "kcf" / "seq0.txt", delimiter=",")
    assert result.shape == (6, 4) and np.isfinite(result).all()
    # a perfect result under each convention: the invalid frames count in the denominator
    perfect = results / "folder" / "perfect"
    perfect.mkdir()
    for name, boxes in gts.items():
        write_gt(perfect / f"{name}.txt", boxes)
    import json

    for convention in conv.CONVENTIONS:
        path = tmp_path / f"{convention}.json"
        code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results,
                             "--trackers", "perfect", "kcf", "--convention", convention, "--json", path)
        assert code == 0, lines
        scores = json.loads(path.read_text())["trackers"]["perfect"]
        assert all(np.isfinite(v) for v in (scores["success_auc"], scores["precision_20"]))
        # seq0: 3 of 6 frames have a valid GT box; IoU 1 passes the thresholds below 1 (20 of 21)
        thresholds = conv.SUCCESS_THRESHOLDS_GOT10K if convention == "got10k" else conv.SUCCESS_THRESHOLDS
        passing = np.sum(thresholds < 1 - 1e-9) / len(thresholds)
        valid_seq0 = 3 / 6  # NaN, zero and negative boxes fail every threshold under all three conventions
        assert scores["success_auc"] == pytest.approx((valid_seq0 + 1) / 2 * passing, abs=1e-9)
    # a NaN or empty first box cannot start a tracker: exit 2 naming file:1, before any sequence ran
    for first, needle in (([np.nan] * 4, "the ground truth of frame 1 is NaN"), ([5, 5, 0, 0], "the ground truth of frame 1 has size 0x0")):
        bad = gts["seq1"].copy()
        bad[0] = first
        write_gt(root / "seq1" / "groundtruth.txt", bad)
        fresh = tmp_path / f"fresh{len(needle)}"
        code, _, lines = cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf",
                             "--results", fresh, "--quiet")
        assert code == 2
        one_line_error(lines, f"{root / 'seq1' / 'groundtruth.txt'}:1: {needle}")
        assert not fresh.exists()  # seq0 comes first but was not run: the check precedes the run
        # hift eval still scores such a sequence (got10k puts the NaN first box in the result)
        for convention in conv.CONVENTIONS:
            code, _, lines = cli(capsys, "eval", "--dataset", "folder", "--root", root, "--results", results,
                                 "--trackers", "kcf", "--convention", convention)
            assert code == 0, lines


# --- runtime failures: exit 1 naming the frame, finished sequences kept ---------------------------

def test_bad_frames_in_hift_test_name_the_frame_and_resume_continues(bench, tmp_path, capsys):
    root, gts = bench
    results = tmp_path / "res"
    folder = results / "folder" / "medianflow"
    bad = root / "seq1" / "img" / "0003.jpg"
    original = bad.read_bytes()
    bad.write_bytes(b"\xff\xd8 not a jpeg")
    args = ["test", "--dataset", "folder", "--root", root, "--tracker", "medianflow", "--results", results, "--quiet"]
    code, _, lines = cli(capsys, *args)
    assert code == 1
    one_line_error(lines, "seq1", bad, "does not decode")
    assert len((folder / "seq0.txt").read_text().splitlines()) == 6 and not (folder / "seq1.txt").exists()
    # a frame of another size: medianflow would fail inside OpenCV; the run names the frame instead
    cv2.imwrite(str(bad), np.zeros((20, 30, 3), np.uint8))
    code, _, lines = cli(capsys, *args, "--resume")
    assert code == 1
    one_line_error(lines, "seq1", bad, "frame is 30x20, the first frame 64x48")
    bad.write_bytes(original)
    code, out, _ = cli(capsys, *args, "--resume")
    assert code == 0 and "1 sequences run, 1 skipped" in out
    assert len((folder / "seq1.txt").read_text().splitlines()) == len(gts["seq1"]) == 6


def test_opencv_failures_become_one_line_errors():
    from hift.tracking.peers import create_peer

    tracker = create_peer("medianflow")
    rng = np.random.default_rng(0)
    tracker.init(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (10, 10, 20, 16))
    with pytest.raises(HiftError, match=r"^medianflow: OpenCV failed in update \(.*Assertion failed") as error:
        tracker.update(rng.integers(0, 256, (20, 30, 3), dtype=np.uint8))
    assert "\n" not in str(error.value) and not isinstance(error.value, InputError)


# --- hift demo ----------------------------------------------------------------------------------

def test_demo_bad_input(bench, tmp_path, capsys, checkpoint):
    root, gts = bench
    weights = ["--weights", checkpoint, "--device", "cpu", "--threads", "1"]
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    empty = tmp_path / "empty"
    empty.mkdir()
    not_video = tmp_path / "clip.mp4"
    not_video.write_bytes(b"not a video")
    for args, needles in (
        (["--source", tmp_path / "none"], [tmp_path / "none", "no such file or folder"]),
        (["--source", empty], [empty, "no frames"]),
        (["--source", not_video], [not_video, "not a readable video"]),
        (["--source", root / "seq0" / "img", "--init", "1,2,3"], ["--init: expected 4"]),
        (["--source", root / "seq0" / "img", "--out", blocker / "out"], [blocker / "out", "cannot create the output folder"]),
    ):
        code, _, lines = cli(capsys, "demo", *args, *weights)
        assert code == 2, args
        one_line_error(lines, *needles)
    code, _, lines = cli(capsys, "demo", "--source", root / "seq0" / "img", "--weights", tmp_path / "no.pt")
    assert code == 2
    one_line_error(lines, tmp_path / "no.pt", "no such checkpoint file")
    # ground truth beside the frames whose first box is NaN: name file:1 and ask for --init
    gt = gts["seq0"].copy()
    gt[0] = np.nan
    write_gt(root / "seq0" / "groundtruth.txt", gt)
    code, _, lines = cli(capsys, "demo", "--source", root / "seq0" / "img", *weights, "--out", tmp_path / "d")
    assert code == 2
    one_line_error(lines, f"{root / 'seq0' / 'groundtruth.txt'}:1:", "pass --init")


def test_demo_bad_frame_keeps_the_boxes_before_it(bench, tmp_path, capsys, checkpoint):
    root, gts = bench
    gt = gts["seq0"].copy()
    gt[1] = np.nan  # an absent target is normal in ground truth: no warning
    write_gt(root / "seq0" / "groundtruth.txt", gt)
    bad = root / "seq0" / "img" / "0003.jpg"
    bad.write_bytes(b"broken")
    out = tmp_path / "demo"
    code, _, lines = cli(capsys, "demo", "--source", root / "seq0" / "img", "--weights", checkpoint,
                         "--device", "cpu", "--threads", "1", "--out", out)
    assert code == 1
    one_line_error(lines, bad, "does not decode", f"the 2 frames before it are in {out / 'boxes.txt'}")
    assert not [l for l in lines if "warning" in l.lower()]
    boxes = np.loadtxt(out / "boxes.txt", delimiter=",")
    assert boxes.shape == (2, 4) and np.allclose(boxes[0], gts["seq0"][0])


# --- hift export / hift bench: checkpoint and option errors ---------------------------------------

def test_export_and_bench_bad_input(tmp_path, capsys, checkpoint):
    not_checkpoint = tmp_path / "notes.pt"
    not_checkpoint.write_text("hello")
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    for args, needles in (
        (["export", tmp_path / "o", "--weights", tmp_path / "none.pt"], [tmp_path / "none.pt", "no such checkpoint"]),
        (["export", tmp_path / "o", "--weights", not_checkpoint], [not_checkpoint, "PyTorch checkpoint"]),
        (["export", blocker / "o", "--weights", checkpoint], [blocker / "o", "cannot create the output folder"]),
        (["export", tmp_path / "o", "--weights", checkpoint, "--calibration-frames", "0"], ["--calibration-frames"]),
        (["bench", "--weights", tmp_path / "none.pt", "--frames", "2", "--repeats", "1"], [tmp_path / "none.pt"]),
        (["bench", "--weights", not_checkpoint, "--frames", "2", "--repeats", "1"], [not_checkpoint]),
        (["bench", "--frames", "1"], ["--frames must be at least 2"]),
        (["bench", "--repeats", "0"], ["--repeats must be at least 1"]),
    ):
        if args[0] == "export":
            pytest.importorskip("onnx")
        code, _, lines = cli(capsys, *args)
        assert code == 2, args
        one_line_error(lines, *needles)


# --- Ctrl-C, kill and kill -9 during hift test -----------------------------------------------------

N_SEQUENCES, N_FRAMES = 12, 60  # long enough that the signal lands mid-run on a busy 2-core machine


@pytest.fixture(scope="module")
def interrupt_bench(tmp_path_factory):
    """N_SEQUENCES sequences of N_FRAMES 240x320 frames and the result files of an uninterrupted KCF run over them."""
    base = tmp_path_factory.mktemp("interrupt")
    gts = make_benchmark(base / "bench", N_SEQUENCES, N_FRAMES, size=(240, 320), seed=7)
    assert main(["test", "--dataset", "folder", "--root", str(base / "bench"), "--tracker", "kcf",
                 "--results", str(base / "reference"), "--quiet"]) == 0
    reference = {name: (base / "reference" / "folder" / "kcf" / f"{name}.txt").read_text() for name in gts}
    return base, gts, reference


def _check_results(folder: Path, gts):
    """Every result or time file present has one line per frame; returns the finished sequences
    and the leftover temporary files (the atomic writer's hidden ``.<name>.*.tmp.txt``)."""
    finished = []
    for name, gt in gts.items():
        for path in (folder / f"{name}.txt", folder / f"{name}_time.txt"):
            if path.exists():
                assert len(path.read_text().splitlines()) == len(gt), f"partial file {path}"
        if (folder / f"{name}.txt").exists():
            assert (folder / f"{name}_time.txt").exists()  # the time file is written first
            finished.append(name)
    expected = {f"{n}.txt" for n in gts} | {f"{n}_time.txt" for n in gts} | {".hift_run.json"}
    others = [p.name for p in folder.iterdir() if p.name not in expected] if folder.is_dir() else []
    assert all(name.startswith(".") and ".tmp" in name for name in others), others
    return finished, others


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["ctrl-c", "kill", "kill-9"])
def test_interrupted_hift_test_leaves_no_partial_file_and_resume_finishes(interrupt_bench, tmp_path, capsys, sig):
    base, gts, reference = interrupt_bench
    results = tmp_path / "res"
    folder = results / "folder" / "kcf"
    args = ["test", "--dataset", "folder", "--root", str(base / "bench"), "--tracker", "kcf",
            "--results", str(results), "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    # A shell starts background jobs with SIGINT ignored, and Python keeps an ignored SIGINT ignored:
    # give the child the default disposition so that Ctrl-C reaches it however pytest was started.
    # held right after the first result file is in place: the signal lands mid-run, whatever the machine's speed
    held = HeldRun(tmp_path / "barrier", args, after_replace="seq0.txt", stdout=subprocess.PIPE,
                   stderr=subprocess.PIPE, text=True, env=env,
                   preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    held.wait_held(timeout=120)
    process = held.process
    process.send_signal(sig)
    held.release()
    _, stderr = process.communicate(timeout=60)
    finished, leftovers = _check_results(folder, gts)
    assert 1 <= len(finished) < N_SEQUENCES, "the signal did not land mid-run"
    if sig == signal.SIGKILL:
        assert process.returncode == -signal.SIGKILL
        # kill -9 can stop the atomic writer between creating its temporary file and renaming it;
        # plant such a leftover (half a result, named after the killed writer) for an unfinished
        # sequence: --resume must not take it, and removes it
        from hift.io.atomic import _HOST

        last = f"seq{N_SEQUENCES - 1}"
        stale = folder / f".{last}.{_HOST}-{process.pid}-abcd_123.tmp.txt"
        stale.write_text(reference[last][: len(reference[last]) // 2])
    else:
        assert process.returncode == (130 if sig == signal.SIGINT else 143)
        assert leftovers == []  # Ctrl-C and kill unwind: the temporary file is removed
        lines = stderr.strip().splitlines()
        assert lines[-1] == (f"hift: interrupted: {len(finished)} of {N_SEQUENCES} sequences finished, kept in "
                             f"{folder}; run the same command with --resume to finish"), lines
        assert not any("Traceback" in line for line in lines)
    code, out, _ = cli(capsys, *args, "--resume")
    assert code == 0
    assert f"{N_SEQUENCES - len(finished)} sequences run, {len(finished)} skipped" in out
    finished, leftovers = _check_results(folder, gts)
    assert sorted(finished) == sorted(gts) and leftovers == []
    for name in gts:  # KCF is deterministic: resumed results equal the uninterrupted run's
        assert (folder / f"{name}.txt").read_text() == reference[name], name


def test_atomic_writes_of_outputs_fail_in_one_line(tmp_path):
    from hift.io.atomic import write_text_atomic

    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    with pytest.raises(InputError, match="cannot create the output folder"):
        write_text_atomic(blocker / "a" / "b.txt", "x")
    folder = tmp_path / "folder"
    (folder / "inside").mkdir(parents=True)
    with pytest.raises(InputError, match=r"cannot write there \(Is a directory\)"):
        write_text_atomic(folder, "x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocker", "folder"]  # no temporary file left behind


def test_gray_and_16_bit_benchmark_frames_are_accepted(bench, tmp_path, capsys):
    root, gts = bench
    for index, path in enumerate(sorted((root / "seq0" / "img").iterdir())):
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(path.with_suffix(".png")), gray.astype(np.uint16) * 257 if index % 2 else gray)
        path.unlink()
    code, out, lines = cli(capsys, "test", "--dataset", "folder", "--root", root, "--tracker", "kcf",
                           "--results", tmp_path / "res", "--quiet")
    assert code == 0, lines
    assert len((tmp_path / "res" / "folder" / "kcf" / "seq0.txt").read_text().splitlines()) == len(gts["seq0"])
