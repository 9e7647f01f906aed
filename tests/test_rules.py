"""Numbers checked by rule, with cases generated from the schemas (the parser's options and the
configuration dataclasses), so an option or field added later is covered without a new case."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import re
import types
import typing

import pytest

from d2bc.cli import SEED_MAX, build_parser
from d2bc.config import RunConfig
from d2bc.errors import D2BCError
from d2bc.experiments import run_preset as preset


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command words, parser) of every command, nested ones included."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))
    if path:
        yield path, parser


def _numeric_options():
    cases = []
    for path, parser in _commands(build_parser()):
        for action in parser._actions:
            if action.option_strings and getattr(action.type, "__name__", "") in (
                "seed", "count", "number", "int", "float"
            ):  # fmt: skip
                cases.append((path, parser, action))
    return cases


OPTIONS = _numeric_options()


def test_every_number_option_has_a_checked_type():
    assert len(OPTIONS) >= 10
    raw = [(p, a.dest) for p, _, a in OPTIONS if a.type in (int, float)]
    assert raw == []


def _minimal_argv(parser: argparse.ArgumentParser) -> list[str]:
    """Values for the required arguments, so that only the option under test can fail."""
    argv = []
    for action in parser._actions:
        if not action.option_strings and action.dest != "help":
            argv.append(str(next(iter(action.choices))) if action.choices else "x")
        elif action.required:
            argv += [action.option_strings[0], "x"]
    return argv


def _bad_values(action: argparse.Action) -> list[str]:
    name = action.type.__name__
    if name == "seed":
        return ["-1", str(SEED_MAX + 1), "1.5"]
    if name == "count":
        return ["-3", "0", "two"]
    return ["inf", "nan", "x"]


@pytest.mark.parametrize(
    ("path", "parser", "action"), OPTIONS, ids=[f"{' '.join(p)} {a.dest}" for p, _, a in OPTIONS]
)
def test_a_bad_number_is_refused_by_the_parser_naming_the_option(path, parser, action, capsys):
    for bad in _bad_values(action):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([*_minimal_argv(parser), action.option_strings[0], bad])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert action.option_strings[0] in err and bad in err, (path, err)


def test_good_numbers_pass():
    parser = build_parser()
    args = parser.parse_args(["train", "s", "--out", "o", "--seed", str(SEED_MAX), "--epochs", "1"])
    assert args.seed == SEED_MAX and args.epochs == 1


def _fields(cls: type, prefix: str = ""):
    """(dotted name, type) of every leaf field of a configuration dataclass."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            yield from _fields(hint, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", hint


def _numeric(hint) -> tuple[str, type] | None:
    """('scalar' | 'list', int | float) for the numeric fields; None for the others."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if hint in (int, float):
        return "scalar", hint
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1:
        return _numeric(args[0])
    if typing.get_origin(hint) is tuple and args and args[0] in (int, float):
        return "list", args[0]
    return None


CONFIG_FIELDS = [(n, k) for n, h in _fields(RunConfig) if (k := _numeric(h))]


def test_the_schema_has_numbers_of_every_kind():
    kinds = {k for _, k in CONFIG_FIELDS}
    assert {("scalar", int), ("scalar", float), ("list", int), ("list", float)} <= kinds


@pytest.mark.parametrize(("name", "kind"), CONFIG_FIELDS, ids=[n for n, _ in CONFIG_FIELDS])
def test_a_bad_configuration_number_is_refused_naming_the_field(name, kind):
    base = preset("claw/quick")
    shape, number = kind
    if shape == "scalar":
        bad = ["-1"] if number is int else ["Infinity", "NaN", "-Infinity"]
    else:  # the preset's list with its first entry made bad (the length stays right)
        value = functools.reduce(getattr, name.split("."), base)
        rest = ", ".join(json.dumps(v) for v in value[1:])
        firsts = ["-4", "0"] if number is int else ["NaN", "Infinity"]
        bad = [f"[{', '.join(x for x in (first, rest) if x)}]" for first in firsts]
    for value in bad:
        with pytest.raises(D2BCError, match="^" + re.escape(f"override.{name}")):
            base.with_overrides([f"{name}={value}"]).validate()


@pytest.mark.parametrize(("raw", "expected"), [("abc", 30.0), ("-1", 30.0), ("inf", 30.0),
                                               ("5", 5.0), (None, 30.0)])  # fmt: skip
def test_a_bad_progress_interval_is_ignored_with_one_warning(monkeypatch, capsys, raw, expected):
    from d2bc import progress

    if raw is None:
        monkeypatch.delenv("TQDM_MININTERVAL", raising=False)
    else:
        monkeypatch.setenv("TQDM_MININTERVAL", raw)
    progress.log_interval.cache_clear()
    try:
        assert progress.log_interval() == expected
        err = capsys.readouterr().err
        assert ("TQDM_MININTERVAL" in err) == (raw is not None and expected == 30.0)
    finally:
        progress.log_interval.cache_clear()
