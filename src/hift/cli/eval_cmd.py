"""``hift eval``: score result files against a benchmark's annotations (no frames needed)."""

from __future__ import annotations

import sys
from pathlib import Path

from hift.errors import InputError


def add_parser(subparsers):
    from argparse import SUPPRESS

    from hift.cli.common import add_segments_argument
    from hift.cli.vocabulary import CommaList, deprecated
    from hift.evaluation.benchmarks import DATASETS
    from hift.evaluation.conventions import ALL_CONVENTIONS

    parser = subparsers.add_parser(
        "eval", help="score result files: success AUC, precision, normalized precision, FPS; tables and plots",
        description="Score RESULTS/<dataset>/<tracker>/<seq>.txt against the benchmark's annotations. Only the "
                    "annotations are read, so --root may be the benchmark folder or an annotation-only folder "
                    "of <seq>.txt files. Every report names the convention used.")
    parser.add_argument("--dataset", action=CommaList, required=True, metavar="NAME",
                        help=f"benchmark ({', '.join(DATASETS)}; with --convention vot also a VOT-format folder "
                             "named VOT<year>); several (A,B, or repeated) add their mean")
    parser.add_argument("--root", action="append", required=True, metavar="DIR",
                        help="benchmark or annotation folder: one per --dataset in the same order, or one folder "
                             "holding a <dataset>/ subfolder for each")
    parser.add_argument("--results", required=True, metavar="DIR", help="results folder (RESULTS)")
    parser.add_argument("--tracker", dest="trackers", action=CommaList, metavar="A,B",
                        help="trackers to score, comma-separated (default: all folders)")
    parser.add_argument("--trackers", dest="trackers", action=deprecated("--tracker A,B", CommaList), help=SUPPRESS)
    parser.add_argument("--sequences", action="append", metavar="A,B", help="only these sequences")
    add_segments_argument(parser)
    parser.add_argument("--convention", default="hift", choices=ALL_CONVENTIONS,
                        help="hift (default: HiFT's bundled toolkit, the paper's numbers), pysot (pysot-toolkit), "
                             "got10k (got10k 0.1.3's OTB-style experiments), pytracking (pytracking's analysis), "
                             "got10k_ao (GOT-10k's AO, SR@0.5, SR@0.75) or vot (accuracy, robustness, EAO of "
                             "`hift test --protocol vot` results); docs/evaluation.md lists their rules")
    parser.add_argument("--eao-interval", metavar="LOW,HIGH", help="vot only: the sequence lengths over which EAO "
                        "is averaged (default 100,356, the VOT2016-2018 stacks; VOT2019: 46,291)")
    parser.add_argument("--attributes", action="store_true", help="also per-attribute tables (and plots)")
    parser.add_argument("--oracle", action="store_true",
                        help="also score each tracker's boxes with the ground truth's size (NAME+gt_size) and "
                             "with its centre (NAME+gt_centre): how much of the error is size and how much "
                             "position (one-pass conventions)")
    parser.add_argument("--plots", metavar="DIR", help="write success and precision plots (PNG and PDF) here")
    parser.add_argument("--json", metavar="FILE", help="write the scores as JSON")
    parser.add_argument("--markdown", metavar="FILE", help="write Markdown tables")
    parser.add_argument("--latex", metavar="FILE", help="write LaTeX tables")
    parser.add_argument("--html", metavar="FILE", help="write one self-contained HTML report (plots, sortable "
                        "tables, per-attribute and per-sequence results, precision against speed)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _interval(text):
    """``--eao-interval LOW,HIGH`` as (low, high), None when not given."""
    if text is None:
        return None
    parts = text.split(",")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts) or int(parts[0]) > int(parts[1]):
        raise InputError(f"--eao-interval: expected LOW,HIGH with 0 <= LOW <= HIGH, got {text!r}")
    return int(parts[0]), int(parts[1])


def _roots(datasets, roots):
    if len(roots) == len(datasets):
        return [Path(r) for r in roots]
    if len(roots) == 1:
        root = Path(roots[0])
        return [root / d if (root / d).is_dir() else root for d in datasets]
    raise InputError(f"give one --root per --dataset ({len(datasets)}) or a single --root, not {len(roots)}")


def run(args) -> int:
    from hift.evaluation import report as rep
    from hift.cli.common import load_benchmark_for
    from hift.evaluation.benchmarks import canonical_name
    from hift.evaluation.oracle import ORACLES
    from hift.evaluation.results import warnings_to_stderr
    from hift.io.atomic import write_text_atomic

    from hift.evaluation.vot import is_vot_dataset, load_vot

    from hift.io.guard import guard_command

    guard_command("eval", args)
    vot = args.convention == "vot"  # VOT datasets by their own name; the image size bounds the overlaps
    datasets = [d if vot and is_vot_dataset(d) else canonical_name(d) for d in args.dataset]
    reports, benchmarks = [], []
    with warnings_to_stderr():
        for dataset, root in zip(datasets, _roots(datasets, args.root)):
            if vot and is_vot_dataset(dataset):
                benchmark = load_vot(dataset, root, args.sequences and [n for v in args.sequences for n in v.split(",")])
            else:
                benchmark = load_benchmark_for(dataset, root, args.sequences, args.segments, frames=vot)
            if not args.quiet:  # a header first (a missing folder's error before it); the bar follows and clears
                named = args.trackers or rep.list_trackers(args.results, benchmark.name)
                print(f"hift eval: scoring {', '.join(named)} of {args.results} on {benchmark.name}", file=sys.stderr,
                      flush=True)
            reports.append(rep.evaluate(benchmark, args.results, args.trackers, args.convention,
                                        progress=not args.quiet, eao_interval=_interval(args.eao_interval),
                                        oracles=tuple(ORACLES) if args.oracle else ()))
            benchmarks.append(_with_frames(benchmark, dataset, root, args) if args.html else benchmark)
    mean = rep.mean_report(reports) if len(reports) > 1 else None
    shown = reports + ([mean] if mean is not None else [])
    print("\n\n".join(rep.format_terminal(r, attributes=args.attributes and r is not mean) for r in shown))
    if args.json:
        write_text_atomic(args.json, rep.format_json(reports, mean))
    if args.markdown:
        write_text_atomic(args.markdown, rep.format_markdown(shown, attributes=args.attributes))
    if args.latex:
        write_text_atomic(args.latex, rep.format_latex(shown))
    if args.plots:
        from hift.evaluation.plots import plot_all, run_palette

        paths, palette = [], run_palette(reports)
        for r in shown:
            paths += plot_all(r, args.plots, attributes=args.attributes and r is not mean, palette=palette)
        print(f"hift eval: {len(paths)} plot files in {args.plots}")
    if args.html:
        from hift.evaluation.html import write_html

        write_html(args.html, reports, benchmarks, mean)
        print(f"hift eval: report in {args.html}")
    return 0


def _with_frames(benchmark, dataset, root, args):
    """The benchmark with its frame paths, for the report's thumbnails; without them (said once)
    where the frames are not there."""
    import sys
    import warnings

    from hift.cli.common import load_benchmark_for

    try:
        with warnings.catch_warnings():  # said already when the benchmark was read for scoring
            warnings.simplefilter("ignore")
            return load_benchmark_for(dataset, root, args.sequences, args.segments, frames=True)
    except InputError as error:
        print(f"hift eval: {dataset}: no first-frame thumbnails in the report ({error})", file=sys.stderr)
        return benchmark
