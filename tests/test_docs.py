"""Docs that cannot rot: every `d2bc ...` command in the README, docs/ and the changelog parses
with the real command line, names a known experiment and one of its presets."""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

from d2bc.cli import build_parser
from d2bc.experiments import EXPERIMENTS, load_experiment, run_presets

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]
PLACEHOLDERS = {"EXPERIMENT": "claw", "N": "1"}


def commands(page: Path) -> list[tuple[str, str, bool]]:
    """(where, command, whole) for each one-line d2bc command: code-block lines (whole command
    lines) and inline code (which may name a command without its required arguments)."""
    found, in_code = [], False
    for number, line in enumerate(page.read_text().splitlines(), 1):
        where = f"{page.relative_to(ROOT)}:{number}"
        if line.startswith("```"):
            in_code = not in_code
            continue
        if in_code:
            text = re.sub(r"\s+#.*$", "", line.strip())
            text = re.sub(r"^(torchrun .*?-m d2bc|\$\(BIN\)/d2bc|d2bc)\b", "d2bc", text)
            if text.startswith("d2bc "):
                found.append((where, text, True))
            continue
        for inline in re.findall(r"`(d2bc [^`]+)`", line):
            if "..." not in inline and "|" not in inline:  # a pattern, not a command
                found.append((where, inline, False))
    return found


ALL = [c for page in PAGES for c in commands(page)]
SUBCOMMANDS = next(
    a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)
).choices


def test_the_pages_hold_commands():
    assert len(ALL) > 30
    assert {c.split()[1] for _, c, _ in ALL} >= {"reproduce", "train", "probe", "seeds", "info"}
    assert sum(whole for *_, whole in ALL) > 15


@pytest.mark.parametrize(("where", "command", "whole"), ALL, ids=[w for w, *_ in ALL])
def test_every_documented_command_parses(where, command, whole, capsys):
    words = [PLACEHOLDERS.get(w, w) for w in shlex.split(command)[1:]]
    assert words[0] in SUBCOMMANDS, f"{where}: unknown subcommand in `{command}`"
    sub = SUBCOMMANDS[words[0]]
    for word in words[1:]:
        if word.startswith("--"):
            option = word.partition("=")[0]
            assert option in sub._option_string_actions, f"{where}: unknown {option} in `{command}`"
    if not whole:
        return
    try:
        args = build_parser().parse_args(words)
    except SystemExit:
        pytest.fail(f"{where}: `{command}` does not parse: {capsys.readouterr().err.strip()}")
    if hasattr(args, "experiment"):
        assert args.experiment in EXPERIMENTS, f"{where}: unknown experiment in `{command}`"
        if "--preset" in words:
            presets = load_experiment(args.experiment).presets
            assert args.preset in presets, f"{where}: unknown preset {args.preset!r}"
    elif args.command == "train" and "--preset" in words:
        assert args.preset in run_presets(), f"{where}: unknown run preset {args.preset!r}"


def test_a_wrong_preset_or_option_is_caught():
    """The checks above can fail: a made-up option and preset are refused."""
    parsed = build_parser().parse_args(["reproduce", "claw", "--preset", "nope", "--out", "x"])
    assert parsed.preset not in load_experiment("claw").presets
    assert "--no-such-option" not in SUBCOMMANDS["reproduce"]._option_string_actions
