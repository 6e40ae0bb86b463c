"""A hostile user's probe of the sixteen defects of issue 29 ("no command overwrites its own
inputs, writes outside its folders, or mixes two runs into one result"), each tried in several
spellings, through ``python -m hift`` in a scratch folder.

    PYTHONPATH=src python scripts/reliability_probe.py [--only WORD] [--keep DIR]

Every case checks its exit code and first words, that an error is one ``hift: error:`` line and
no traceback, and that no input (frames, benchmark, weights, configs, peer and model folders)
changed or gained a file. One line per case; exit 1 when any case fails. Cases that need what
the machine lacks (xvfb-run for the mouse selection) say so and are not counted.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

INPUTS = ("f", "tiny", "bench", "clip.avi", "w.pt", "w2.pt", "configs", "onnx", "peer")  # what no case may change
TIMEOUT = 300  # seconds per command


@dataclass
class Case:
    """One command: the defect it probes (issue 29's number), its arguments after ``hift``, the
    exit codes allowed, words its first stderr line must hold, and a check of its own (a
    callable of (stdout, stderr lines) giving a problem or None)."""

    defect: int
    name: str
    argv: Sequence[str]
    codes: Sequence[int] = (2,)
    words: Sequence[str] = ()
    check: Optional[Callable] = None
    one_line: bool = True  # an exit 2 or 1: exactly one line on stderr
    env: Dict[str, str] = field(default_factory=dict)


def run_hift(argv, env=None, timeout=TIMEOUT):
    """(exit code, stdout, stderr lines, seconds) of ``python -m hift ARGV`` here."""
    start = time.monotonic()
    try:
        done = subprocess.run([sys.executable, "-m", "hift", *map(str, argv)], capture_output=True, text=True,
                              timeout=timeout, env={**os.environ, **(env or {})})
    except subprocess.TimeoutExpired:
        return None, "", [f"(timed out after {timeout} s)"], time.monotonic() - start
    return done.returncode, done.stdout, done.stderr.strip().splitlines(), time.monotonic() - start


def snapshot() -> Dict[str, str]:
    """Digest of every file under the inputs, by path (links as their target's name)."""
    digests = {}
    for name in INPUTS:
        root = Path(name)
        for path in [root] if root.is_file() else sorted(root.rglob("*")) if root.is_dir() else []:
            if path.is_symlink():
                digests[str(path)] = "-> " + os.readlink(path)
            elif path.is_file():
                digests[str(path)] = hashlib.sha256(path.read_bytes()).hexdigest()
            elif path.is_dir():
                digests[str(path)] = "folder"
    return digests


def judge(case: Case, code, out: str, lines: List[str], before: Dict[str, str]) -> Optional[str]:
    """The first problem of one finished case, None when it behaved."""
    after = snapshot()
    changed = sorted(set(before) ^ set(after) | {k for k in before if k in after and before[k] != after[k]})
    if changed:
        return f"inputs changed: {', '.join(changed[:3])}"
    if code not in case.codes:
        return f"exit {code}, expected {'/'.join(map(str, case.codes))}: {(lines or [''])[-1][:160]}"
    if any("Traceback" in line for line in lines):
        return "a traceback"
    errors = [line for line in lines if line.startswith("hift: error:")]
    # hift's own notes may come first (the backend that auto chose), then the one error line, last
    if code in (1, 2) and case.one_line and (len(errors) != 1 or lines[-1] != errors[0]
                                             or not all(line.startswith("hift") for line in lines)):
        return f"not one error line: {lines[:3]}"
    first = errors[0] if errors else (lines[0] if lines else out.split("\n")[0])
    missing = [word for word in case.words if word not in first]
    if missing:
        return f"{missing[0]!r} not in {first[:200]!r}"
    return case.check(out, lines) if case.check else None


# ---------------------------------------------------------------------------------------------
# The scratch folder


def make_inputs() -> None:
    """Frames, a benchmark, two checkpoints, configs, and the hostile files of the cases."""
    import numpy as np

    from hift.data.synthetic import make_sequence, write_sequence
    from hift.io.checkpoint import save_checkpoint
    from hift.models.hift import build_model
    import cv2
    import torch

    for index in range(3):
        write_sequence(Path("bench") / f"seq{index}", *make_sequence(seed=index, num_frames=12, size=(96, 128)))
    shutil.copytree("bench/seq0/img", "f")
    video = cv2.VideoWriter("clip.avi", cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
    for path in sorted(Path("f").iterdir()):
        video.write(cv2.imread(str(path)))
    video.release()
    Path("tiny").mkdir()
    for index in range(3):
        cv2.imwrite(f"tiny/{index:04d}.png", np.full((1, 1, 3), 90, np.uint8))
    for seed, name in ((0, "w.pt"), (1, "w2.pt")):
        torch.manual_seed(seed)
        save_checkpoint(Path(name), build_model())
    configs = Path("configs")
    configs.mkdir()
    (configs / "bin.yaml").write_bytes(b"epochs: 1\n\xff\xfe\x00garbage")
    (configs / "dup.yaml").write_text("extends: cpu_smoke\nepochs: 1\nepochs: 2\n")
    (configs / "nested.yaml").write_text("extends: cpu_smoke\nvalidation:\n  frames: 4\n  frames: 8\n")
    (configs / "base_dup.yaml").write_text("extends: dup.yaml\n")
    (configs / "val.yaml").write_text("extends: cpu_smoke\nvalidation:\n  root: ../bench\n")
    Path("onnx").mkdir()
    (Path("onnx") / "hift.json").write_text("{}")
    Path("peer").mkdir()
    make_hostile_files()


def make_hostile_files() -> None:
    """Links, a FIFO, a socket, damaged checkpoints, an existing file."""
    import pickle

    os.symlink("/nonexistent/x.txt", "dangling.txt")
    os.symlink("loop.txt", "loop.txt")
    os.symlink("nowhere_folder", "gone")
    os.symlink("f", "flink")
    os.symlink(os.path.abspath("w.pt"), "wlink.pt")
    os.link("w.pt", "whard.pt")
    os.mkfifo("srcfifo")
    sock = socket.socket(socket.AF_UNIX)
    sock.bind("srcsock")
    sock.close()
    data = bytearray(Path("w.pt").read_bytes())
    for number, fraction in enumerate((0.3, 0.5, 0.7, 0.9)):
        flipped = bytearray(data)
        flipped[int(len(data) * fraction)] ^= 0xFF
        Path(f"flip{number}.pt").write_bytes(bytes(flipped))
    Path("noise.pt").write_bytes(os.urandom(4096))
    Path("raw.pt").write_bytes(pickle.dumps({"state_dict": {"x": [1, 2, 3]}}, protocol=4))
    Path("afile").write_text("keep")
    Path("keep.onnx").write_text("keep")
    Path("outdir").mkdir()


# ---------------------------------------------------------------------------------------------
# The cases

TRACK = ["track", "f", "--init", "20,20,30,24", "--weights", "w.pt", "--quiet", "--threads", "1"]
TEST = ["test", "--dataset", "folder", "--root", "bench", "--quiet"]


def outputs_cases() -> List[Case]:
    """Defects 1-3 and 7: outputs onto inputs, into input folders, out of --results, through links."""
    inside = "lies inside the input"
    cases = [Case(1, f"track --boxes {out}", TRACK + ["--boxes", out], words=words) for out, words in (
        ("f/0003.jpg", ["--boxes", "input SOURCE"]), ("f/../f/0003.jpg", ["input SOURCE"]),
        ("flink/0003.jpg", ["input SOURCE"]), ("f/boxes.txt", [inside]), ("f/new/boxes.txt", [inside]),
        ("flink/new.txt", [inside]), ("w.pt", ["is the input --weights"]), ("wlink.pt", ["is the input --weights"]),
        ("whard.pt", ["is the input --weights"]))]
    cases += [Case(1, "track --boxes onto its SOURCE video", ["track", "clip.avi", "--init", "20,20,30,24", "--weights",
                   "w.pt", "--boxes", "clip.avi"], words=["is the input SOURCE"]),
              Case(1, "track --boxes and --save-video one file", TRACK + ["--boxes", "v.mp4", "--save-video", "v.mp4"],
                   words=["is also --boxes"]),
              Case(1, "eval --json and --markdown one file", ["eval", "--dataset", "folder", "--root", "bench",
                   "--results", "res_kcf", "--json", "r.out", "--markdown", "r.out"], words=["is also --json"]),
              Case(1, "track --save-video onto the weights", TRACK + ["--save-video", "w.pt"], words=["--weights"]),
              Case(1, "eval --json onto an annotation", ["eval", "--dataset", "folder", "--root", "bench",
                   "--results", "res_kcf", "--json", "bench/seq0/groundtruth.txt"], words=["inside the input --root"]),
              Case(1, "eval --markdown onto a result it scores", ["eval", "--dataset", "folder", "--root", "bench",
                   "--results", "res_kcf", "--markdown", "res_kcf/folder/kcf/seq0.txt"], words=[inside]),
              Case(1, "eval --plots among the tracker folders", ["eval", "--dataset", "folder", "--root", "bench",
                   "--results", "res_kcf", "--plots", "res_kcf/folder/plots"], words=[inside]),
              Case(1, "export a checkpoint onto its weights by a link", ["export", "--format", "checkpoint",
                   "wlink.pt", "--weights", "w.pt"], words=["is the input --weights"]),
              Case(1, "export into the model folder it reads", ["export", "onnx/again", "--weights", "onnx"],
                   words=[inside]),
              Case(1, "demo --out inside its source", ["demo", "--source", "f", "--out", "f/demo"], words=[inside]),
              Case(1, "test --results inside the dataset", TEST + ["--tracker", "kcf", "--results", "bench/res"],
                   words=[inside]),
              Case(1, "test --results inside a peer folder", TEST + ["--tracker", "nano3", "--nano3-dir", "peer",
                   "--results", "peer/res"], words=[inside]),
              Case(1, "train --out inside its config's data", ["train", "--config", "configs/val.yaml", "--out",
                   "bench/run", "--dry-run"], words=[inside, "validation.root"]),
              Case(1, "prepare --out inside --root", ["prepare", "got10k", "--root", "bench", "--out", "bench/c"],
                   words=[inside])]
    cases += [Case(2, f"test --name {name!r}", TEST + ["--tracker", "kcf", "--results", "res_names", "--name", name],
                   words=["--name", "single folder name"], check=_nothing_at("res_names"))
              for name in ("../../escaped", "/abs/path", "<script>alert(1)</script>", "..", ".", "", " ", "a\nb")]
    cases += [Case(3, f"{what} a {kind} link", [a.replace("{link}", link) for a in template], words=[label, word])
              for what, label, template in (
                  ("track --boxes", "--boxes", TRACK + ["--boxes", "{link}"]),
                  ("track --save-video", "--save-video", TRACK + ["--save-video", "{link}"]),
                  ("bench --json", "--json", ["bench", "--json", "{link}"]),
                  ("export OUT", "OUT", ["export", "{link}", "--weights", "w.pt"]))
              for kind, link, word in (("dangling", "dangling.txt", "does not exist"), ("looping", "loop.txt", "loops"))]
    cases += [Case(3, "track --boxes under a dangling folder link", TRACK + ["--boxes", "gone/boxes.txt"],
                   words=["does not exist"], check=_nothing_at("nowhere_folder"))]
    cases += [Case(7, "bench --json a folder, before benchmarking", ["bench", "--weights", "missing.pt", "--json",
                   "outdir"], words=["--json", "is a folder"]),
              Case(7, "export onnx onto a file, before the model", ["export", "keep.onnx", "--weights", "missing.pt"],
                   words=["OUT", "not a folder"])]
    return cases


def _nothing_at(path: str) -> Callable:
    def check(out, lines):
        return f"{path} was created" if os.path.lexists(path) and not os.path.islink(path) else None
    return check


def runs_cases() -> List[Case]:
    """Defects 5 and 13: shards of another tracker, eval of a mixture, bad --shard values."""
    cases = [Case(5, "a shard of mosse into kcf's folder", TEST + ["--tracker", "mosse", "--name", "kcf", "--results",
                  "res_kcf", "--shard", "2/3"], words=["another run", "tracker 'kcf'"]),
             Case(5, "--resume of mosse into kcf's folder", TEST + ["--tracker", "mosse", "--name", "kcf",
                  "--results", "res_kcf", "--resume"], words=["another run"]),
             Case(5, "eval of a consistent folder", ["eval", "--dataset", "folder", "--root", "bench", "--results",
                  "res_kcf", "--quiet"], codes=(0,), one_line=False)]
    cases += [Case(13, f"--shard {shard!r}", TEST + ["--tracker", "kcf", "--results", "res_shard", "--shard", shard],
                   words=["--shard"]) for shard in ("", "-1/2", "0/2", "3/2", "1/0", "a/b", "1/2/3", "1//2")]
    return cases


def checkpoint_cases() -> List[Case]:
    """Defects 6, 8, 9: damaged checkpoints, full devices, whole one-line messages."""
    cases = [Case(6, f"one flipped byte ({name})", ["track", "f", "--init", "20,20,30,24", "--weights", name,
                                                     "--quiet", "--boxes", f"o_{name}.txt"], codes=(0, 2),
                  check=_same_boxes_or_refused(f"o_{name}.txt")) for name in (f"flip{i}.pt" for i in range(4))]
    cases += [Case(8, "export a checkpoint to /dev/full", ["export", "--format", "checkpoint", "/dev/full", "--weights",
                   "w.pt"], codes=(1,), words=["/dev/full", "no space left"]),
              Case(8, "track --boxes /dev/full", TRACK + ["--boxes", "/dev/full"], codes=(1,), words=["/dev/full"]),
              Case(9, "random bytes as --weights", ["track", "f", "--init", "20,20,30,24", "--weights", "noise.pt"],
                   words=["noise.pt", "not a PyTorch checkpoint"], check=_ends_whole),
              Case(9, "a raw pickle as --weights", ["track", "f", "--init", "20,20,30,24", "--weights", "raw.pt"],
                   words=["raw.pt"], check=_ends_whole)]
    return cases


def _same_boxes_or_refused(out: str) -> Callable:
    def check(stdout, lines):
        if not os.path.exists(out):
            return None  # refused
        return None if Path(out).read_text() == Path("o_w.txt").read_text() else "loaded and tracked other boxes"
    return check


def _ends_whole(out, lines):
    line = lines[-1] if lines else ""
    return None if line.endswith((")", ".", "refused", "run")) else f"cut: {line[-60:]!r}"


def config_cases() -> List[Case]:
    """Defects 10-12: binary and duplicate-key configs, existing files as --out, special sources."""
    train = ["train", "--out", "run_x", "--dry-run", "--config"]
    return [Case(10, "a binary config", train + ["configs/bin.yaml"], words=["not a YAML text file"]),
            Case(10, "a folder as config", train + ["configs"], words=["configs"]),
            Case(10, "/dev/zero as config", train + ["/dev/zero"], words=["/dev/zero"]),
            Case(10, "train --out an existing file", ["train", "--config", "cpu_smoke", "--out", "afile", "--dry-run"],
                 words=["--out", "not a folder"]),
            Case(11, "a key twice", train + ["configs/dup.yaml"], words=["'epochs' given twice"]),
            Case(11, "a nested key twice", train + ["configs/nested.yaml"], words=["'frames' given twice"]),
            Case(11, "a key twice in the base of extends", train + ["configs/base_dup.yaml"], words=["given twice"]),
            Case(12, "a FIFO as SOURCE", ["track", "srcfifo", "--init", "1,1,10,10"], words=["is a FIFO"]),
            Case(12, "a socket as SOURCE", ["track", "srcsock", "--init", "1,1,10,10"], words=["is a socket"]),
            Case(12, "/dev/zero as SOURCE", ["track", "/dev/zero", "--init", "1,1,10,10"], words=["is a device"])]


def report_cases() -> List[Case]:
    """Defect 14: names from result folders in the reports."""
    evaluate = ["eval", "--dataset", "folder", "--root", "bench", "--results", "res_names14", "--quiet"]
    return [Case(14, "markup and | in the Markdown report", evaluate + ["--markdown", "r.md"], codes=(0,),
                 one_line=False, check=_markdown_escaped),
            Case(14, "^ and braces in the LaTeX report", evaluate + ["--latex", "r.tex"], codes=(0,), one_line=False,
                 check=lambda out, lines: "x^2 {a}" in Path("r.tex").read_text() and "written raw into r.tex" or None),
            Case(14, "a terminal escape sequence as a tracker folder", ["eval", "--dataset", "folder", "--root",
                 "bench", "--results", "res_escape", "--quiet"], words=["control character"],
                 check=lambda out, lines: "\x1b" in out + "".join(lines) and "printed to the terminal" or None)]


def _markdown_escaped(out, lines):
    text = Path("r.md").read_text()
    return "a name written raw into r.md" if "<svg" in text or "a|b" in text else None


def box_cases() -> List[Case]:
    """Defect 16: boxes reaching outside the frame, tiny frames, more segments than frames."""
    track = ["track", "f", "--weights", "w.pt", "--quiet", "--backend", "eager", "--threads", "1"]
    return [Case(16, "--init 0,0,1e9,1e9", track + ["--init", "0,0,1e9,1e9", "--boxes", "o16.txt"], codes=(0,),
                 words=["clipped"], one_line=False, check=_inside_frame("o16.txt", 128, 96)),
            Case(16, "--init -50,-50,80,80", track + ["--init", "-50,-50,80,80", "--boxes", "o16b.txt"], codes=(0,),
                 words=["clipped"], one_line=False),
            Case(16, "--init nan,1,5,5", track + ["--init", "nan,1,5,5"], words=["--init"]),
            Case(16, "--init 1,1,inf,5", track + ["--init", "1,1,inf,5"], words=["--init"]),
            Case(16, "--init 1,1,-5,5", track + ["--init", "1,1,-5,5"], words=["--init"]),
            Case(16, "--init off the frame", track + ["--init", "500,500,5,5"], words=["outside"]),
            Case(16, "1x1 frames", ["track", "tiny", "--init", "0,0,1,1", "--weights", "w.pt", "--quiet"], codes=(0,),
                 words=["1x1 pixels"], one_line=False),
            Case(16, "--segments 1000", TEST + ["--tracker", "kcf", "--results", "res_seg", "--segments", "1000"],
                 codes=(0,), words=["--segments 1000"], one_line=False),
            Case(16, "--segments 0", TEST + ["--tracker", "kcf", "--results", "res_seg0", "--segments", "0"],
                 words=["TRE needs at least 2 runs"])]


def _inside_frame(out: str, width: int, height: int) -> Callable:
    def check(stdout, lines):
        import numpy as np

        boxes = np.loadtxt(out, delimiter=",", ndmin=2)
        x, y, w, h = boxes[0]
        return None if x >= 0 and y >= 0 and x + w <= width and y + h <= height else f"first box {boxes[0]}"
    return check


# ---------------------------------------------------------------------------------------------
# Cases that run in steps


def killed_resume() -> Optional[str]:
    """Defect 4: ``hift test`` killed (SIGKILL) after its first sequence, then resumed with other
    weights: refused, naming the difference."""
    argv = [sys.executable, "-m", "hift", *TEST, "--tracker", "hift", "--weights", "w.pt", "--backend", "eager",
            "--threads", "1", "--results", "res_kill"]
    process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = Path("res_kill/folder/hift/seq0.txt")
    deadline = time.monotonic() + TIMEOUT
    while process.poll() is None and not first.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    before = snapshot()
    code, out, lines, _ = run_hift(TEST + ["--tracker", "hift", "--weights", "w2.pt", "--backend", "eager",
                                           "--threads", "1", "--results", "res_kill", "--resume"])
    return judge(Case(4, "", [], words=["--resume", "another run", "w2.pt"]), code, out, lines, before)


def selection_interrupt() -> Optional[str]:
    """Defect 15: Ctrl-C in the mouse selection, on an Xvfb display: exit 130, one line, nothing
    on standard output. SIGINT goes to the command's process group, as a terminal sends it."""
    if shutil.which("Xvfb") is None:
        return "SKIP: no Xvfb"
    ready, told = os.pipe()
    server = subprocess.Popen(["Xvfb", "-displayfd", str(told), "-nolisten", "tcp"], pass_fds=(told,),
                              stderr=subprocess.DEVNULL)
    os.close(told)
    display = os.read(ready, 16).decode().strip()
    try:
        process = subprocess.Popen([sys.executable, "-m", "hift", "track", "f", "--weights", "w.pt"],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                                   env={**os.environ, "DISPLAY": f":{display}"})
        first = process.stderr.readline()  # the instructions: the window is about to wait for the mouse
        time.sleep(2)  # a user reads them, then presses Ctrl-C
        os.killpg(process.pid, signal.SIGINT)
        out, err = process.communicate(timeout=60)
    finally:
        server.terminate()
        server.wait()
        os.close(ready)  # kept open while Xvfb runs: closed early, its display stopped answering
    lines = [first.strip()] + err.strip().splitlines()
    if process.returncode != 130 or out or lines[-1] != "hift: interrupted":
        return f"exit {process.returncode}, stdout {out[:60]!r}, stderr {lines}"
    return None


def baseline() -> None:
    """The boxes of the intact weights (the flipped-byte cases compare with them), and results to score."""
    run_hift(["track", "f", "--init", "20,20,30,24", "--weights", "w.pt", "--quiet", "--boxes", "o_w.txt"])
    run_hift(TEST + ["--tracker", "kcf", "--results", "res_kcf"])
    for results, name in (("res_names14", "<svg onload=alert(1)>"), ("res_names14", "a|b"), ("res_names14", "x^2 {a}"),
                          ("res_escape", "esc\x1b[31mred")):
        shutil.copytree("res_kcf/folder/kcf", Path(results) / "folder" / name)


def _chosen(name: str, only: Optional[str]) -> bool:
    return not only or any(word in name for word in only.split(","))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="run only the cases whose name holds one of these words (comma-separated)")
    parser.add_argument("--keep", help="work in this folder (made) and keep it, instead of a temporary one")
    args = parser.parse_args(argv)
    src = str(Path(__file__).resolve().parents[1] / "src")
    os.environ["PYTHONPATH"] = src + os.pathsep + os.environ.get("PYTHONPATH", "")
    sys.path.insert(0, src)
    folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="hift_probe_"))
    folder.mkdir(parents=True, exist_ok=True)
    os.chdir(folder)
    make_inputs()
    baseline()
    cases = outputs_cases() + runs_cases() + checkpoint_cases() + config_cases() + report_cases() + box_cases()
    failures = 0
    for case in cases:
        if not _chosen(case.name, args.only):
            continue
        before = snapshot()
        code, out, lines, seconds = run_hift(case.argv, case.env)
        problem = judge(case, code, out, lines, before)
        failures += problem is not None
        print(f"{'FAIL' if problem else 'ok  '} {case.defect:2d} {case.name} ({seconds:.1f} s): "
              f"{problem or (lines or [out.strip()[:100]])[0][:140]}", flush=True)
    for defect, name, step in ((4, "resume after kill -9 with other weights", killed_resume),
                               (15, "Ctrl-C in the mouse selection", selection_interrupt)):
        if not _chosen(name, args.only):
            continue
        problem = step()
        failures += problem is not None and not problem.startswith("SKIP")
        print(f"{'FAIL' if problem and not problem.startswith('SKIP') else 'ok  '} {defect:2d} {name}: "
              f"{problem or 'as promised'}", flush=True)
    if not args.keep:
        os.chdir("/")
        shutil.rmtree(folder, ignore_errors=True)
    print(f"{failures} case(s) failed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
