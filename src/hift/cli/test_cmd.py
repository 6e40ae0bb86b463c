"""``hift test``: run one tracker over a benchmark and write pysot-format result files."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from pathlib import Path

from hift.errors import InputError
from hift.tracking.peers import TRACKERS


def add_parser(subparsers):
    from hift.cli.common import add_segments_argument, add_tracker_param_argument
    from hift.cli.peer_options import add_peer_arguments, tracker_lines
    from hift.evaluation.benchmarks import DATASETS

    parser = subparsers.add_parser(
        "test", help="run a tracker over a benchmark (one-pass evaluation), writing result files",
        description="Run a tracker over a benchmark. Writes RESULTS/<dataset>/<name>/<seq>.txt (one x,y,w,h "
                    "line per frame, the first being the init box, as in HiFT's test script) and <seq>_time.txt "
                    "(seconds per frame). Evaluate them with `hift eval`.")
    parser.add_argument("--dataset", required=True, help=f"benchmark: {', '.join(DATASETS)}")
    parser.add_argument("--root", required=True, help="benchmark folder (official or HiFT's flattened layout)")
    parser.add_argument("--tracker", required=True, choices=TRACKERS, metavar="NAME",
                        help=f"tracker: {tracker_lines()}")
    parser.add_argument("--results", required=True, metavar="DIR", help="results folder (RESULTS)")
    parser.add_argument("--name", help="folder name of this run under RESULTS/<dataset>/ (default: the tracker name)")
    parser.add_argument("--weights", help="HiFT checkpoint (hift only; default: the shipped model, if any)")
    parser.add_argument("--device", default="auto", help="hift only: auto (CUDA when present), cpu or cuda")
    parser.add_argument("--backend", default="fused", help="hift only: fused (default; the exact fast path), eager "
                        "(plain PyTorch), onnxruntime or int8")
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
    add_peer_arguments(parser)
    return parser


class TrackerMaker:
    """Makes the tracker of ``hift test`` for each sequence, in this process or in a worker (it
    pickles without the tracker, which each process builds once for hift)."""

    def __init__(self, args):
        self.tracker = args.tracker
        self.weights, self.device, self.backend, self.param = args.weights, args.device, args.backend, args.param
        from hift.cli.peer_options import peer_files

        self.files, self.threads = peer_files(args), args.threads
        if self.tracker != "hift" and (args.weights or args.param):
            raise InputError(f"--{'weights' if args.weights else 'param'} is for --tracker hift, not {args.tracker}")
        self._network = None

    def __getstate__(self):
        return {**self.__dict__, "_network": None}

    def __call__(self):
        if self.tracker in ("hift", "nano3"):
            if self._network is None:  # one network; init() restarts the tracker on each sequence
                self._network = self._build()
            return self._network
        return self._build()

    def _build(self):
        if self.tracker == "hift":
            from hift.cli.common import build_hift_tracker

            return build_hift_tracker(self.weights, self.device, self.backend, self.param)
        from hift.tracking.peers import create_peer

        return create_peer(self.tracker, self.files, self.threads)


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


def run(args) -> int:
    from hift.cli.common import load_benchmark_for, set_threads
    from hift.evaluation.experiment import run_benchmark
    from hift.evaluation.parallel import parse_shard, shard_benchmark, threads_per_worker, usable_cores
    from hift.evaluation.results import warnings_to_stderr

    with warnings_to_stderr():
        threads = threads_per_worker(args.workers, args.threads)  # a bad --workers or --threads fails now
        if args.workers > 1 and args.workers * threads > usable_cores():
            print(f"hift test: warning: {args.workers} workers x {threads} threads on {usable_cores()} cores: "
                  "they will slow each other down", file=sys.stderr)
        shard = parse_shard(args.shard) if args.shard is not None else None  # '' is refused too
        if args.workers == 1:
            set_threads(args.threads)
        benchmark = load_benchmark_for(args.dataset, args.root, args.sequences, args.segments, frames=True)
        if shard is not None:
            benchmark = shard_benchmark(benchmark, *shard)
            if not benchmark.sequences:
                print(f"hift test: shard {args.shard} of {benchmark.name} holds no sequences", file=sys.stdout)
                return 0
        from hift.io.guard import guard_test
        guard_test(args, benchmark.name)
        make_tracker = TrackerMaker(args)
        make_tracker()  # a missing model or peer fails now, in this process
        name = args.name or args.tracker
        from hift.evaluation.run_record import make_record
        from hift.io.run_records import RunRecords

        folder, record = Path(args.results) / benchmark.name / name, make_record(args.tracker, args.weights,
                                                                                 args.param, args.backend)
        records = RunRecords(folder, record, resume=args.resume, shard=args.shard).check()
        try:
            with _terminate_as_interrupt():
                summary = run_benchmark(make_tracker, benchmark, args.results, name, resume=args.resume,
                                        progress=not args.quiet, workers=args.workers, threads=args.threads,
                                        records=records)
        except KeyboardInterrupt as interrupt:
            if getattr(args, "debug", False):
                raise
            # every result file is written atomically: what exists is complete, the rest is absent
            print(f"hift: interrupted: finished sequences are kept in {Path(args.results) / benchmark.name / name}; "
                  "run the same command with --resume to finish", file=sys.stderr)
            return 143 if isinstance(interrupt, _Terminated) else 130
    print(f"hift test: {summary.line()}", file=sys.stdout)
    return 0
