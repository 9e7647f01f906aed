"""The one list of policies. A policy class declares what the rest of d2bc needs to know (kind,
display name, whether it samples and the name of its noise stream, whether it takes
Diffusion-2BC's alpha, whether experiments train it unasked) and registers itself; policy kinds, method names and order in tables,
run-folder names, result fingerprints and the trainer's alpha handling all come from here.

    @register_policy
    class MyPolicy(Policy):
        kind, name = "my_policy", "My-Policy"
"""

from __future__ import annotations

import importlib
import os
from importlib.metadata import entry_points
from typing import Any

from d2bc.errors import D2BCError
from d2bc.names import PLUGIN_GROUP  # entry points of installed packages that register policies

PLUGIN_ENV = "D2BC_PLUGINS"  # or: comma-separated module names to import

_REGISTRY: dict[str, Any] = {}  # kind -> policy class, in registration order


def register_policy(cls: Any) -> Any:
    """Class decorator: make `cls` (a `Policy` subclass) trainable, loadable and reportable."""
    for attribute in ("kind", "name"):
        if not getattr(cls, attribute, ""):
            raise D2BCError(f"{cls.__name__}: a registered policy must set `{attribute}`")
    if cls.kind in _REGISTRY and _REGISTRY[cls.kind] is not cls:
        raise D2BCError(f"policy kind {cls.kind!r} is registered twice")
    _REGISTRY[cls.kind] = cls
    return cls


def policy_kinds() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def compared_kinds() -> tuple[str, ...]:
    """The kinds an experiment trains when it names none: every registered one not opt-in."""
    return tuple(kind for kind, cls in _REGISTRY.items() if not cls.opt_in)


def policy_class(kind: str) -> Any:
    if kind not in _REGISTRY:
        raise D2BCError(f"policy.kind = {kind!r} is invalid: expected one of {policy_kinds()}")
    return _REGISTRY[kind]


def method_name(kind: str) -> str:
    """The name tables and figures use for `kind` (e.g. "Diffusion-2BC")."""
    return policy_class(kind).name


def method_slug(kind: str) -> str:
    """The run-folder name of `kind` (e.g. "diffusion-2bc")."""
    return kind.replace("_", "-")


def method_order() -> tuple[str, ...]:
    """Method names in registration order: the order of every table's rows."""
    return tuple(cls.name for cls in _REGISTRY.values())


def load_plugins() -> None:
    """Import the modules that register policies from outside the package: every entry point
    in the `d2bc.policies` group, and the modules named in $D2BC_PLUGINS."""
    for point in entry_points(group=PLUGIN_GROUP):
        point.load()
    for name in filter(None, (m.strip() for m in os.environ.get(PLUGIN_ENV, "").split(","))):
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise D2BCError(f"{PLUGIN_ENV}: cannot import {name!r} ({exc})") from exc
