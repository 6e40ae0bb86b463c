"""``hift`` entry point: one sub-command per module ``hift.cli.<name>_cmd``.

Each command module provides ``add_parser(subparsers)`` (returns its parser) and ``run(args)``
(returns an exit code). Errors derived from :class:`hift.errors.HiftError` are printed as one
line (``hift: error: ...``) with their exit code; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys

from hift import __version__
from hift.errors import HiftError

# Order is the order of ``hift --help``.
COMMANDS = ["track", "demo", "test", "eval", "train", "prepare", "bench", "export", "doctor"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit code 2, like every other input error
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hift", description="HiFT tracker: track, test, evaluate, train, deploy.")
    parser.add_argument("--version", action="version", version=f"hift {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"hift.cli.{name}_cmd")
        except ModuleNotFoundError as error:
            if error.name == f"hift.cli.{name}_cmd":
                continue  # command not part of this build
            raise
        sub = module.add_parser(subparsers)
        sub.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                         help="show tracebacks instead of one-line errors")
        sub.set_defaults(_run=module.run)
    from hift.cli.vocabulary import flag_table

    parser.formatter_class = argparse.RawDescriptionHelpFormatter  # the table keeps its lines
    parser.epilog = flag_table(parser)
    return parser


def _join_negative_values(argv):
    """``--init -10,-5,30,30`` -> ``--init=-10,-5,30,30`` (and ``--shard -1/2``): argparse would take
    the value for an option."""
    out = []
    for token in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and re.match(r"^-\d[\d.eE+-]*([,/]|$)", token):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def share_cpu_fairly(environ=os.environ) -> None:
    """Make idle OpenMP threads sleep instead of spinning, for every command, before torch is
    imported (libgomp reads it once); a policy or spin count the user set is kept.

    libgomp's default keeps idle threads spinning for about a millisecond between parallel
    regions; beside other processes those threads take the time the working one needs. Measured
    with ``hift bench`` of the EfficientNet-Lite0 model (fused, 2 threads) on a 2-core EPYC shared with other
    jobs, one interleaved run: spinning 0.34 FPS, and 0.19 beside two more busy processes; a
    10000-spin count 1.51 and 1.21; passive 2.76 and 2.53. ``hift train``'s data workers need it too."""
    if "torch" in sys.modules or "OMP_WAIT_POLICY" in environ or "GOMP_SPINCOUNT" in environ:
        return
    environ["OMP_WAIT_POLICY"] = "PASSIVE"


def main(argv=None) -> int:
    share_cpu_fairly()
    # before cv2 is imported: OpenCV's own WARN lines (camera probing, DNN targets) and FFmpeg's
    # decoder chatter are not for the user; hift says what went wrong in its own line
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    parser = build_parser()
    argv = _join_negative_values(list(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    debug = getattr(args, "debug", False)
    try:
        code = args._run(args)
    except HiftError as error:
        if debug:
            raise
        print(f"hift: error: {error}", file=sys.stderr)
        return error.exit_code
    except KeyboardInterrupt:
        if debug:
            raise
        print("hift: interrupted", file=sys.stderr)
        return 130
    except Exception as error:  # a bug or an environment failure: still one line, traceback on --debug
        if debug:
            raise
        text = str(error).strip().splitlines()[0] if str(error).strip() else ""
        print(f"hift: error: unexpected {type(error).__name__}{': ' + text if text else ''} "
              f"(rerun with --debug for the traceback)", file=sys.stderr)
        return 1
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
