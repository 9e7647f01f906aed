"""The one typed loader of d2bc's configurations (run, policy, presets): nested dataclasses from
plain JSON-like dicts, every value checked against its field's type, and errors that name the
field and what was expected.

Hand-written rather than a configuration library (draccus, tyro, pydantic): it is one screen,
it keeps the rules a saved file needs (unknown and, for saved runs, missing keys refused; a
field added later states what its absence meant in `metadata["absent"]`), and it adds no
dependency to the policy files a user loads.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any

from d2bc.errors import D2BCError


def check(ok: bool, name: str, value: object, expected: str) -> None:
    """One field's rule: `name = value is invalid: expected ...` when `ok` is false."""
    if not ok:
        raise D2BCError(f"{name} = {value!r} is invalid: expected {expected}")


def from_dict(cls: type, data: Any, source: str, complete: bool = False) -> Any:
    """Build a (nested) dataclass from a plain dict, checking every value against the field's
    type and rejecting unknown keys by name; with `complete`, missing keys too (a saved run's
    configuration must say everything, never fall back to today's defaults; a field added
    later names the value its absence meant in its metadata, "absent")."""
    if not isinstance(data, dict):
        raise D2BCError(
            f"{source}: expected a mapping for {cls.__name__}, got {type(data).__name__} {data!r}"
        )
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise D2BCError(
            f"{source}: unknown field(s) {unknown} for {cls.__name__}; known: {sorted(fields)}"
        )
    if complete:  # a field added after a file was saved says what its absence meant
        data = {**{n: f.metadata["absent"] for n, f in fields.items() if "absent" in f.metadata},
                **data}  # fmt: skip
    missing = sorted(set(fields) - set(data))
    if complete and missing:
        raise D2BCError(f"{source}: missing field(s) {missing} of {cls.__name__}")
    hints = typing.get_type_hints(cls)
    for name, value in data.items():  # a field's own smallest whole number, said before the rule
        low = fields[name].metadata.get("minimum")
        if (
            low is not None
            and isinstance(value, int)
            and not isinstance(value, bool)
            and value < low
        ):
            raise D2BCError(f"{source}.{name} = {value!r} is invalid: expected an integer >= {low}")
    kwargs = {
        name: _typed(value, hints[name], f"{source}.{name}", complete)
        for name, value in data.items()
    }
    return cls(**kwargs)


def _typed(value: Any, hint: Any, name: str, complete: bool) -> Any:
    """`value` as the type `hint` describes, or an error naming the field and the type."""
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, name, complete)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _typed(value, inner, name, complete)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise D2BCError(f"{name} = {value!r} is invalid: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        if len(value) != len(args):
            raise D2BCError(f"{name} = {list(value)!r} is invalid: expected {len(args)} entries")
        entries = tuple(
            _typed(v, a, f"{name}[{i}]", complete)
            for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
        if any(a is int for a in args) and not all(v >= 1 for v in entries):
            # the rule for every list of whole numbers: sizes (widths, shapes, hidden layers)
            raise D2BCError(f"{name} = {list(value)!r} is invalid: expected sizes >= 1")
        return entries
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif hint is str:
        ok = isinstance(value, str)
    else:
        return value
    if not ok:
        expected = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
        raise D2BCError(
            f"{name} = {value!r} ({type(value).__name__}) is invalid: expected {expected[hint]}"
        )
    # The rules for every number, before each field's own check of its meaning: no whole
    # number in a configuration is negative (counts, sizes, seeds), none is infinite or NaN.
    if hint is int and value < 0:
        raise D2BCError(f"{name} = {value!r} is invalid: expected an integer >= 0")
    if hint is float and not math.isfinite(value):
        raise D2BCError(f"{name} = {value!r} is invalid: expected a finite number")
    return value
