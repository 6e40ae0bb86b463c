"""One vocabulary of flags: every flag of every command is in the table of `hift --help` (built
from the parsers), a flag takes one form of value everywhere (the listed differences aside),
lists are comma-separated, `--out` is a folder and `--tracker` a list in every command that takes
them, every command that builds hift takes `--param`, and old spellings still work with one
warning line."""

from __future__ import annotations

import argparse

import pytest

from hift.cli import vocabulary as vocab
from hift.cli.main import build_parser, main


@pytest.fixture(scope="module")
def parser():
    return build_parser()


def _visible(uses):
    return [(command, action) for command, action in uses
            if action.help != argparse.SUPPRESS and not hasattr(action, "replaces")]


def test_every_flag_of_every_command_is_in_the_table(parser, capsys):
    uses = vocab.flag_uses(parser)
    shown = {flag for flag, found in uses.items() if _visible(found)}
    assert shown == set(vocab.MEANINGS), (shown ^ set(vocab.MEANINGS))  # none missing, none stale
    with pytest.raises(SystemExit):
        main(["--help"])
    help_text = capsys.readouterr().out
    table = help_text[help_text.index("flags (the same flag"):]
    for flag in shown:
        commands = ", ".join(command for command, _ in uses[flag])
        row = [line for line in table.splitlines() if line.strip().startswith(f"{flag} ") or line.strip() == flag
               or line.strip().startswith(f"{flag}  ")]
        assert len(row) == 1 and vocab.MEANINGS[flag] in row[0] and f"[{commands}]" in row[0], (flag, row)


def test_a_flag_takes_one_form_of_value_in_every_command(parser):
    differing = {}
    for flag, uses in vocab.flag_uses(parser).items():
        forms = {vocab.value_form(action) for _, action in _visible(uses)}
        if len(forms) > 1:
            differing[flag] = forms
    assert set(differing) == set(vocab.DIFFERENCES), differing  # a new difference must be listed, with why


def test_lists_are_comma_separated_everywhere(parser):
    for flag, uses in vocab.flag_uses(parser).items():
        for command, action in uses:
            if isinstance(action, vocab.CommaList):
                items = list(action.item_choices[:2]) if action.item_choices else ["a", "b"]
                namespace = argparse.Namespace(**{action.dest: None})
                action(parser, namespace, [",".join(items)], flag)
                assert getattr(namespace, action.dest) == items, (command, flag)
            elif not isinstance(action, argparse._AppendAction):  # a repeatable flag: one value each time
                assert action.nargs not in ("+", "*"), f"{command} {flag}: a space-separated list"


def test_out_is_a_folder_and_tracker_a_list_in_every_command(parser):
    uses = vocab.flag_uses(parser)
    assert {command for command, _ in uses["--out"]} >= {"track", "demo", "train", "prepare"}
    for command, action in uses["--out"]:
        assert vocab.value_form(action) == "DIR", command
    assert {command for command, _ in uses["--tracker"]} == {"test", "bench", "eval"}
    for command, action in uses["--tracker"]:
        assert isinstance(action, vocab.CommaList) and vocab.value_form(action) == "A,B", command
    # every command that builds a hift tracker from --weights takes its tracker parameters
    weights = {command for command, _ in uses["--weights"]}
    assert weights == {command for command, _ in uses["--param"]} and {"track", "test", "bench"} <= weights


def test_the_table_lists_the_old_meaning_of_track_out(parser):
    table = vocab.flag_table(parser)
    old = table[table.index("old spellings"):]
    assert "--out FILE -> --boxes (track)" in old and "--peer -> --tracker (bench)" in old
    assert "--out DIR " in table and "--boxes FILE " in table
    assert "--out" not in vocab.DIFFERENCES and "--tracker" not in vocab.DIFFERENCES


def test_new_spellings_parse_without_a_word_on_standard_error(parser, capsys, tmp_path):
    args = parser.parse_args(["eval", "--dataset", "DTB70", "--root", "r", "--results", "x", "--tracker", "a,b",
                              "--tracker", "c"])
    assert args.trackers == ["a", "b", "c"]
    assert parser.parse_args(["bench", "--tracker", "csrt"]).trackers == ["csrt"]
    assert parser.parse_args(["bench", "--tracker", "hift,nano", "--param", "lr=0.2"]).trackers == ["hift", "nano"]
    test = parser.parse_args(["test", "--dataset", "DTB70", "--root", "r", "--results", "x", "--tracker",
                              "hift,nano,csrt"])
    assert test.trackers == ["hift", "nano", "csrt"]
    for folder in (str(tmp_path), str(tmp_path / "new") + "/"):  # an existing folder, or one written DIR/
        track = parser.parse_args(["track", "clip.mp4", "--out", folder])
        assert (track.out, track.boxes, track.old_boxes) == (folder, None, None)
    track = parser.parse_args(["track", "clip.mp4", "--boxes", "b.txt"])
    assert (track.out, track.boxes) == (None, "b.txt")
    assert parser.parse_args(["prepare", "vid", "--root", "r", "--out", "o", "--splits", "train,val"]).splits == [
        "train", "val"]
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("argv, dest, value, replacement", [
    (["eval", "--dataset", "DTB70", "--root", "r", "--results", "x", "--trackers", "a", "b"], "trackers", ["a", "b"],
     "--tracker A,B"),
    (["bench", "--peer", "csrt"], "trackers", ["csrt"], "--tracker"),
    (["bench", "--peer", "nano", "csrt"], "trackers", ["nano", "csrt"], "--tracker"),
    (["track", "clip.mp4", "--out", "no_such_folder/boxes.txt"], "old_boxes", "no_such_folder/boxes.txt", "--boxes"),
    (["train", "--no-progress"], "quiet", True, "--quiet"),
    (["prepare", "vid", "--root", "r", "--out", "o", "--splits", "train", "val"], "splits", ["train", "val"],
     "--splits train,val"),
])
def test_old_spellings_work_with_one_warning_line(parser, capsys, argv, dest, value, replacement):
    assert getattr(parser.parse_args(argv), dest) == value
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hift: deprecated: ") and replacement in err[0], err


def test_a_tracker_outside_the_list_is_refused_naming_it(parser, capsys):
    for argv in (["bench", "--tracker", "hift,bogus"],
                 ["test", "--dataset", "DTB70", "--root", "r", "--results", "x", "--tracker", "csrt,bogus"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
        assert "invalid choice: 'bogus'" in capsys.readouterr().err, argv


def test_a_list_item_outside_the_choices_is_refused(capsys):
    parser = argparse.ArgumentParser(prog="p")
    parser.add_argument("--pick", action=vocab.CommaList, choices=("x", "y"))
    assert parser.parse_args(["--pick", "x,y"]).pick == ["x", "y"]
    with pytest.raises(SystemExit):
        parser.parse_args(["--pick", "x,z"])
    assert "invalid choice: 'z'" in capsys.readouterr().err
