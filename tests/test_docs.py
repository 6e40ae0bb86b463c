"""The user documentation agrees with the code it describes, and speaks of the product as it is.

The pages: README.md (short, links out), docs/*.md (the detail), MODEL.md (the shipped model's
card), BENCHMARKS.md (every measured figure, one dated table). Links, commands, options, presets
and figure IDs named in them are checked against the files, the parsers and the table.
"""
import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MODEL = ROOT / "MODEL.md"
BENCHMARKS = ROOT / "BENCHMARKS.md"
DOC_PAGES = sorted((ROOT / "docs").glob("*.md"))
OWN_PAGES = [README, MODEL, BENCHMARKS, *DOC_PAGES]

# words of a lab notebook, not of a product (issue 26): in README.md and MODEL.md they may appear
# only in the section that documents the tests' data
HISTORY_WORDS = re.compile(r"stage [0-9]|tried|correction|lesson|scratch|\.\./shared", re.IGNORECASE)
TEST_DATA_HEADING = "Test data"
README_MAX_LINES = 150
SETUP_COMMANDS = (
    'python3 -m venv .venv && . .venv/bin/activate && pip install "torch==2.13.0" -e . '
    "&& hift demo --out demo_out",
    'python3 -m venv .venv && . .venv/bin/activate && pip install "torch==2.13.0" '
    '-e ".[test,onnx,openvino,efficientnet,train]" && python -m pytest -q -p no:cacheprovider -n 2 --dist loadfile',
)
COMMANDS = ["track", "test", "eval", "train", "prepare", "bench", "export", "demo"]


def sections(text):
    """(heading, body) of each level-2 section; the text before the first heading has heading ''."""
    parts = re.split(r"^## (.+)$", text, flags=re.MULTILINE)
    return [("", parts[0])] + list(zip(parts[1::2], parts[2::2]))


def github_anchor(heading):
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path):
    """The anchors of every heading of a Markdown file."""
    return {github_anchor(h) for h in re.findall(r"^#{1,6} (.+)$", path.read_text(), flags=re.MULTILINE)}


def fenced_blocks(text):
    """The contents of the fenced code blocks of a Markdown text."""
    return re.findall(r"^```[a-z]*\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)


def hift_invocations(text):
    """Each ``hift COMMAND ...`` of the page's code blocks and inline code, as (command, rest)."""
    pieces = []
    for block in fenced_blocks(text):
        joined = re.sub(r"\\\n", " ", block)
        for line in joined.splitlines():
            pieces.extend(re.split(r"&&|;|\|(?!\w)", line.split(" #")[0]))
    pieces.extend(re.findall(r"`([^`\n]*\bhift (?:%s)\b[^`\n]*)`" % "|".join(COMMANDS), text))
    found = []
    for piece in pieces:
        match = re.search(r"\bhift (%s)\b(.*)" % "|".join(COMMANDS), piece)
        if match:
            found.append((match.group(1), match.group(2)))
    return found


@pytest.fixture(scope="module")
def parser_options():
    """command -> the option strings its parser accepts."""
    from hift.cli.main import build_parser

    parser = build_parser()
    choices = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    return {name: {s for action in sub._actions for s in action.option_strings}
            for name, sub in choices.items()}


def test_readme_begins_with_the_two_setup_commands():
    text = README.read_text()
    first_block = fenced_blocks(text)[0]
    lines = [line for line in first_block.splitlines() if line and not line.startswith("#")]
    assert lines == list(SETUP_COMMANDS)
    assert text.index("```") < text.index("\n## "), "the set-up commands come before any section"


def test_readme_is_short():
    count = len(README.read_text().splitlines())
    assert count < README_MAX_LINES, f"README.md has {count} lines; the detail belongs in docs/"


@pytest.mark.parametrize("path", [README, MODEL], ids=lambda p: p.name)
def test_readme_and_model_card_carry_no_history(path):
    outside = [(heading, body) for heading, body in sections(path.read_text()) if heading != TEST_DATA_HEADING]
    hits = [f"{heading or '(top)'}: {line.strip()}" for heading, body in outside
            for line in body.splitlines() if HISTORY_WORDS.search(line)]
    assert not hits, hits


def test_only_the_test_data_section_speaks_of_the_shared_folder():
    for path in OWN_PAGES:
        for heading, body in sections(path.read_text()):
            if path == README and heading == TEST_DATA_HEADING:
                continue
            assert "../shared" not in body, f"{path.name}, section {heading or '(top)'}"
    assert "../shared" in dict(sections(README.read_text()))[TEST_DATA_HEADING]


@pytest.mark.parametrize("path", OWN_PAGES, ids=lambda p: p.name)
def test_docs_speak_of_the_product_not_of_work_periods(path):
    text = path.read_text()
    assert not re.search(r"\bsessions?\b", text, re.IGNORECASE)
    assert not re.search(r"no gpu (was|is) available|\bawait|not .{0,40}\byet\b", text, re.IGNORECASE)


@pytest.mark.parametrize("path", OWN_PAGES, ids=lambda p: p.name)
def test_every_relative_link_and_anchor_exists(path):
    text = path.read_text()
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links, path.name
    for link in links:
        if re.match(r"[a-z]+://", link):
            continue
        target, _, anchor = link.partition("#")
        target_path = (path.parent / target).resolve() if target else path
        assert target_path.exists(), f"{path.name}: {link}"
        if anchor:
            assert anchor in anchors(target_path), f"{path.name}: {link} (anchor)"


def test_readme_links_every_docs_page():
    text = README.read_text()
    for page in [*DOC_PAGES, MODEL, BENCHMARKS]:
        assert page.relative_to(ROOT).as_posix() in text, page.name
    for name in ("training", "evaluation", "deployment"):
        assert (ROOT / "docs" / f"{name}.md").exists(), name


@pytest.mark.parametrize("path", OWN_PAGES, ids=lambda p: p.name)
def test_every_command_and_option_named_exists(path, parser_options):
    invocations = hift_invocations(path.read_text())
    assert invocations, path.name
    presets = {p.stem for p in (ROOT / "src" / "hift" / "configs").glob("*.yaml")}
    for command, rest in invocations:
        for option in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", rest):
            assert option in parser_options[command], f"{path.name}: hift {command} {option}"
        config = re.search(r"--config (\S+)", rest)
        if config and "<" not in config.group(1):
            assert config.group(1) in presets, f"{path.name}: preset {config.group(1)}"


# options of other tools that the pages name beside hift's: torchrun, Slurm, pip, pytest-xdist, and the
# scripts/gpu_train_check.py and python -m hift.training.bench measurements; then scripts/distill_gap.py's own
OTHER_TOOLS_OPTIONS = {"--nproc_per_node", "--array", "--cpus-per-task", "--force-reinstall", "--no-deps", "--dist",
                       "--steps", "--batch-size", "--warmup", "--train-layers"}
OTHER_TOOLS_OPTIONS |= set(re.findall(r'add_argument\("(--[a-z][a-z0-9-]*)"',
                                      (ROOT / "scripts" / "distill_gap.py").read_text()))


@pytest.mark.parametrize("path", OWN_PAGES, ids=lambda p: p.name)
def test_every_option_in_code_belongs_to_a_command(path, parser_options):
    """An option named on its own (`--shard K/N`) is still one that some hift command takes."""
    text = path.read_text()
    spans = fenced_blocks(text) + re.findall(r"`([^`\n]+)`", re.sub(r"^```.*?^```", "", text, flags=re.M | re.S))
    named = {o for span in spans for o in re.findall(r"(?<![\w-])(--[a-z][a-z0-9_-]*)", span)}
    known = set().union(*parser_options.values()) | OTHER_TOOLS_OPTIONS
    assert named <= known, f"{path.name}: {sorted(named - known)}"


def test_python_api_in_readme_matches_the_factory():
    """README's ``hift.build_tracker(...)`` call names keywords the factory takes, with its defaults."""
    import inspect

    import hift

    block = next(b for b in fenced_blocks(README.read_text()) if "import hift" in b)
    call = re.search(r"hift\.build_tracker\(([^)]*)\)", block)
    assert call, "README's Python example builds the tracker with hift.build_tracker"
    assert "tracker.init(" in block and "tracker.update(" in block
    signature = inspect.signature(hift.build_tracker)
    assert list(signature.parameters)[:5] == ["weights", "backend", "device", "params", "threads"]
    for keyword, value in re.findall(r"(\w+)=([^,]+)", call.group(1)):
        assert keyword in signature.parameters, keyword
        assert signature.parameters[keyword].default == ast.literal_eval(value), keyword


def benchmark_rows():
    """ID -> cells of each row of BENCHMARKS.md's table."""
    rows = {}
    for line in BENCHMARKS.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and re.fullmatch(r"[A-Z]\d+", cells[0]):
            assert cells[0] not in rows, f"duplicate ID {cells[0]}"
            rows[cells[0]] = cells
    return rows


def test_every_benchmark_row_has_its_command_date_and_cpu():
    rows = benchmark_rows()
    assert len(rows) >= 30
    for row_id, cells in rows.items():
        assert len(cells) == 6, row_id
        _, figure, value, command, date, cpu = cells
        assert figure and value and command and cpu, row_id
        assert re.match(r"\d{4}-\d{2}-\d{2}", date), row_id
    # speed is given as ratios only: no frames per second among the values
    assert not any(re.search(r"\bfps\b", cells[2], re.IGNORECASE) for cells in rows.values())


def test_figure_ids_cited_in_the_docs_exist():
    rows = benchmark_rows()
    for path in [README, MODEL, *DOC_PAGES]:
        cited = set(re.findall(r"\b[AFST]\d{1,2}\b", path.read_text()))  # accuracy, fidelity, speed, tests
        missing = sorted(c for c in cited if c not in rows)
        assert not missing, f"{path.name} cites {missing}"


def test_package_offers_entry_points_lazily():
    """``import hift`` stays torch-free; the entry points import their modules on first use."""
    import subprocess
    import sys

    code = ("import sys, hift; assert 'torch' not in sys.modules, 'import hift pulled in torch'; "
            "assert {'HiFTTracker', 'load_model', 'TrackerParams'} <= set(dir(hift)); "
            "from hift.tracking.tracker import HiFTTracker; from hift.io.checkpoint import load_model; "
            "from hift.tracking.params import TrackerParams; "
            "assert hift.HiFTTracker is HiFTTracker and hift.load_model is load_model; "
            "assert hift.TrackerParams is TrackerParams; "
            "from hift import HiFTTracker as T; assert T is HiFTTracker; "
            "import pytest\n"
            "with pytest.raises(AttributeError): hift.no_such_name")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_tracking_page_names_every_tracker_parameter():
    from dataclasses import fields

    from hift.tracking.params import TrackerParams

    text = (ROOT / "docs" / "tracking.md").read_text()
    start = text.index("- `--param NAME=VALUE`")
    bullet = text[start:text.index("\n\n", start)]
    named = set(re.findall(r"`([a-z0-9_]+)`", bullet))
    missing = [f.name for f in fields(TrackerParams) if f.name not in named]
    assert not missing, f"docs/tracking.md's --param list lacks {missing}"


def test_train_help_lists_every_shipped_preset(capsys):
    from hift.cli.main import main

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    presets = sorted(p.stem for p in (ROOT / "src" / "hift" / "configs").glob("*.yaml"))
    assert presets and all(re.search(rf"\b{name}\b", help_text) for name in presets), presets


LONG_COMMANDS = ["test", "train", "prepare", "track", "demo", "bench", "eval", "export"]


def test_every_long_command_takes_quiet(capsys):
    from hift.cli.main import build_parser

    parser = build_parser()
    for command in LONG_COMMANDS:
        with pytest.raises(SystemExit):
            parser.parse_args([command, "--help"])
        assert "--quiet" in capsys.readouterr().out, command
    # the older spelling still works where it existed, hidden from the help
    for command, extra in (("train", []), ("prepare", ["vid", "--root", "r", "--out", "o"])):
        assert parser.parse_args([command, *extra, "--no-progress"]).quiet, command
        with pytest.raises(SystemExit):
            parser.parse_args([command, "--help"])
        assert "--no-progress" not in capsys.readouterr().out, command


def test_evaluation_page_names_the_peer_files_the_code_looks_for():
    from hift.tracking.nanotrack_v3 import BACKBONE_ONNX, HEAD_ONNX
    from hift.tracking.peers import NANO3_WEIGHTS, NANO_BACKBONE, NANO_NECKHEAD, VIT_NET

    text = (ROOT / "docs" / "evaluation.md").read_text()
    for name in (NANO_BACKBONE, NANO_NECKHEAD, NANO3_WEIGHTS, VIT_NET, BACKBONE_ONNX, HEAD_ONNX):
        assert f"`{name}`" in text, name
