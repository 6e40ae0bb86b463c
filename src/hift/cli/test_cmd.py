"""``hift test``: run one tracker over a benchmark and write pysot-format result files."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from pathlib import Path
from typing import List

from hift.errors import InputError
from hift.tracking.peers import TRACKERS


def add_parser(subparsers):
    from hift.cli.common import add_backend_argument, add_segments_argument, add_tracker_param_argument
    from hift.cli.peer_options import add_peer_arguments, tracker_lines
    from hift.cli.vocabulary import CommaList
    from hift.evaluation.benchmarks import DATASETS

    parser = subparsers.add_parser(
        "test", help="run a tracker over a benchmark (one-pass evaluation), writing result files",
        description="Run a tracker over a benchmark. Writes RESULTS/<dataset>/<name>/<seq>.txt (one x,y,w,h "
                    "line per frame, the first being the init box, as in HiFT's test script) and <seq>_time.txt "
                    "(seconds per frame). Evaluate them with `hift eval`.")
    parser.add_argument("--dataset", required=True, metavar="NAME", help=f"benchmark: {', '.join(DATASETS)}")
    parser.add_argument("--root", required=True, metavar="DIR", help="benchmark folder (official or HiFT's flattened layout)")
    parser.add_argument("--tracker", dest="trackers", required=True, action=CommaList, choices=tuple(TRACKERS),
                        metavar="A,B", help="tracker, or trackers A,B run one after the other, each into its own "
                        f"folder as separate runs would be: {tracker_lines()}")
    parser.add_argument("--results", required=True, metavar="DIR", help="results folder (RESULTS)")
    parser.add_argument("--name", help="folder name of this run under RESULTS/<dataset>/ (default: the tracker name); "
                        "with several trackers, the prefix of each one's folder, NAME-<tracker>")
    parser.add_argument("--weights", help="HiFT checkpoint (hift only; default: the shipped model, if any)")
    parser.add_argument("--device", default="auto", help="hift only: auto (CUDA when present), cpu or cuda")
    add_backend_argument(parser, hift_only=True)
    add_tracker_param_argument(parser)
    parser.add_argument("--sequences", action="append", metavar="A,B",
                        help="only these sequences (comma-separated, may repeat)")
    add_segments_argument(parser)
    parser.add_argument("--resume", action="store_true", help="skip sequences whose result is already complete")
    parser.add_argument("--threads", type=int, help="CPU threads for PyTorch and OpenCV (per worker with --workers; "
                        "default there: the usable cores divided by the workers)")
    parser.add_argument("--workers", type=int, default=1, metavar="N",
                        help="track the sequences in N processes at once (same result boxes as one process)")
    parser.add_argument("--shard", metavar="K/N", help="run only the K-th of N disjoint shares of the sequences "
                        "(sorted by name and dealt out in turn), e.g. one per job of a Slurm array, into one "
                        "shared --results folder; `hift eval` then scores the whole")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--protocol", choices=("ope", "vot"), default="ope", help="ope (default: one pass) or vot "
                        "(VOT's reset-based baseline, trajectories in RESULTS/<dataset>/<name>/baseline/; "
                        "--dataset VOT<year> reads a VOT-format folder ROOT/<seq>/groundtruth.txt)")
    add_peer_arguments(parser)
    return parser


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so that the run unwinds the same way."""


@contextlib.contextmanager
def _terminate_as_interrupt():
    """A plain ``kill`` (SIGTERM) ends the run like Ctrl-C: temporary files are removed on the way out."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise _Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _tracker_maker(args):
    """The factory's :class:`hift.factory.TrackerMaker` for ``--tracker`` and its options."""
    from hift.cli.peer_options import peer_files
    from hift.factory import TrackerMaker

    return TrackerMaker(args.tracker, args.weights, args.backend, args.device, args.param, peer_files(args),
                        args.threads)


def _benchmark_of(args):
    """The benchmark to run (``--shard`` applied), None when the shard holds no sequences."""
    from hift.cli.common import load_benchmark_for
    from hift.evaluation.parallel import parse_shard, shard_benchmark

    shard = parse_shard(args.shard) if args.shard is not None else None  # '' is refused too
    benchmark = load_benchmark_for(args.dataset, args.root, args.sequences, args.segments, frames=True)
    if shard is not None:
        benchmark = shard_benchmark(benchmark, *shard)
        if not benchmark.sequences:
            print(f"hift test: shard {args.shard} of {benchmark.name} holds no sequences", file=sys.stdout)
            return None
    return benchmark


def _check_threads(args) -> None:
    """A bad ``--workers`` or ``--threads`` fails now; too many threads for the cores is a warning."""
    from hift.cli.common import set_threads
    from hift.evaluation.parallel import threads_per_worker, usable_cores

    threads = threads_per_worker(args.workers, args.threads)
    if args.workers > 1 and args.workers * threads > usable_cores():
        print(f"hift test: warning: {args.workers} workers x {threads} threads on {usable_cores()} cores: "
              "they will slow each other down", file=sys.stderr)
    if args.workers == 1:
        set_threads(args.threads)


def _run_recorded(args, make_tracker, benchmark, name: str):
    """Run the benchmark into RESULTS/<dataset>/<name>, its run record written before the first
    sequence and as each finishes (:mod:`hift.io.run_records`), the start-up added after."""
    from hift.evaluation.experiment import run_benchmark
    from hift.evaluation.run_record import make_record
    from hift.io.run_records import RunRecords

    folder = Path(args.results) / benchmark.name / name
    record = make_record(args.tracker, args.weights, args.param, args.backend)
    records = RunRecords(folder, record, resume=args.resume, shard=args.shard).check()
    with _terminate_as_interrupt():
        summary = run_benchmark(make_tracker, benchmark, args.results, name, resume=args.resume,
                                progress=not args.quiet, workers=args.workers, threads=args.threads,
                                records=records)
    if summary.startup_seconds:
        records.add_startup(summary.startup_seconds)  # not in the time files
    return summary


def _run_vot(args) -> int:
    """``hift test --protocol vot``: the supervised run of every sequence, written as vot-toolkit writes it."""
    from hift.cli.common import load_benchmark_for
    from hift.evaluation import vot

    unsupported = [o for o, v in (("--workers", args.workers > 1), ("--shard", args.shard), ("--resume", args.resume),
                                  ("--segments", args.segments)) if v]
    if unsupported:
        raise InputError(f"--protocol vot runs one process over every sequence; not with {', '.join(unsupported)}")
    if vot.is_vot_dataset(args.dataset):
        benchmark = vot.load_vot(args.dataset, Path(args.root), args.sequences and
                                 [n.strip() for v in args.sequences for n in v.split(",")])
    else:
        benchmark = load_benchmark_for(args.dataset, args.root, args.sequences, None, frames=True)
    name = args.name or args.tracker

    def said(sequence: str, failures: int) -> None:
        if not args.quiet:
            print(f"hift test: {sequence}: {failures} failures", file=sys.stderr)

    frames = vot.run_benchmark_supervised(_tracker_maker(args), benchmark, args.results, name, said)
    print(f"hift test: {name} on {benchmark.name} (vot protocol): {len(benchmark)} sequences, {frames} frames; "
          f"trajectories in {Path(args.results) / benchmark.name / name / 'baseline'}")
    return 0


def tracker_runs(args) -> List[argparse.Namespace]:
    """One set of arguments per ``--tracker`` name, each what ``hift test --tracker NAME`` alone
    would get: with several names, ``--name`` (when given) is the prefix of each folder,
    ``NAME-<tracker>``, and ``--weights``/``--param`` go to hift only (an error without hift)."""
    from hift.cli.common import unique_names
    from hift.io.guard import check_name

    names = unique_names(args.trackers, "--tracker")
    if len(names) == 1:
        return [argparse.Namespace(**{**vars(args), "tracker": names[0]})]
    if (args.weights or args.param) and "hift" not in names:
        raise InputError(f"--{'weights' if args.weights else 'param'} is for --tracker hift, not {','.join(names)}")
    prefix = check_name(args.name, "--name") if args.name is not None else None
    runs = []
    for name in names:
        hift_only = {} if name == "hift" else {"weights": None, "param": []}
        folder = f"{prefix}-{name}" if prefix is not None else None
        runs.append(argparse.Namespace(**{**vars(args), **hift_only, "tracker": name, "name": folder}))
    return runs


def _prepared(args, benchmark):
    """The tracker maker of one run, its output folder checked and its tracker built once: a
    missing model or peer fails now, in this process, before any run starts."""
    from hift.io.guard import guard_test

    guard_test(args, benchmark.name)
    _refuse_other_runs(args, benchmark)
    make_tracker = _tracker_maker(args)
    make_tracker()
    return make_tracker


def _refuse_other_runs(args, benchmark) -> None:
    """InputError when a plain run (no ``--resume``, no ``--shard``, which
    :class:`hift.io.run_records.RunRecords` checks) would write into a folder holding results of
    another run: the folder would mix two runs, which ``hift eval`` refuses to score."""
    from hift.evaluation.run_record import make_record
    from hift.io.run_records import first_difference, read_records, record_id

    if args.resume or args.shard:
        return
    folder = Path(args.results) / benchmark.name / (args.name or args.tracker)
    records = read_records(folder) if folder.is_dir() else None
    if records is None:
        return
    record = make_record(args.tracker, args.weights, args.param, args.backend)
    own, stored = record_id(record), records.get("records", {})
    owners = dict(records.get("sequences", {}))
    for path in sorted(folder.glob("*.txt")):  # a result without an entry is the last run's
        if not path.name.startswith(".") and not path.stem.endswith("_time"):
            owners.setdefault(path.stem, records.get("current"))
    for sequence, ident in sorted(owners.items()):
        if ident is None or ident == own or not (folder / f"{sequence}.txt").is_file():
            continue
        other = stored.get(ident, {})
        key, was, now = (("tracker", other.get("tracker"), record["tracker"]) if other.get("tracker") != record["tracker"]
                         else first_difference(other, record) or ("record", ident, own))
        raise InputError(f"--results: {folder} holds results of another run ({sequence}: {key} {was!r}, this run "
                         f"{now!r}); finish that run with its options and --resume, or write into another "
                         "--results or --name")


def _run_one(args, make_tracker, benchmark) -> int:
    """One tracker's run over the benchmark, its summary line printed; 130/143 when interrupted."""
    name = args.name or args.tracker
    try:
        summary = _run_recorded(args, make_tracker, benchmark, name)
    except KeyboardInterrupt as interrupt:
        if getattr(args, "debug", False):
            raise
        # every result file is written atomically: what exists is complete, the rest is absent
        folder = Path(args.results) / benchmark.name / name
        print(f"hift: interrupted: {_finished_count(folder, benchmark)} of {len(benchmark)} sequences finished, "
              f"kept in {folder}; run the same command with --resume to finish", file=sys.stderr)
        return 143 if isinstance(interrupt, _Terminated) else 130
    print(f"hift test: {summary.line()}", file=sys.stdout)
    return 0


def _finished_count(folder: Path, benchmark) -> int:
    """How many sequences of ``benchmark`` have a complete result in ``folder``."""
    from hift.evaluation.experiment import is_finished

    return sum(is_finished(folder / f"{s.name}.txt", len(s)) for s in benchmark.sequences)


def run(args) -> int:
    runs = tracker_runs(args)
    if args.protocol == "vot":
        for one in runs:
            _run_vot(one)
        return 0
    from hift.evaluation.results import warnings_to_stderr

    with warnings_to_stderr():
        _check_threads(args)
        benchmark = _benchmark_of(args)
        if benchmark is None:
            return 0
        makers = [_prepared(one, benchmark) for one in runs]
        for one, make_tracker in zip(runs, makers):
            code = _run_one(one, make_tracker, benchmark)
            if code:
                return code
    return 0
