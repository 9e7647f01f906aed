"""The package's import structure mirrors the data flow: no module imports a layer above it.

cli -> experiments -> report -> evaluate -> train -> compat -> runs, config -> envs -> policies
-> data              (errors, files, progress, hardware, typed: anywhere)
"""

from __future__ import annotations

import ast
from pathlib import Path

import d2bc

PACKAGE = Path(d2bc.__file__).parent
# Each top-level part and the parts it must never import (everything above it in the flow).
FORBIDDEN = {
    "data": {"policies", "envs", "config", "runs", "compat", "train", "evaluate", "report", "experiments", "cli"},
    "policies": {"envs", "config", "runs", "compat", "train", "evaluate", "report", "experiments", "cli"},
    "envs": {"policies", "runs", "compat", "train", "evaluate", "report", "experiments", "cli"},
    "config": {"runs", "compat", "train", "evaluate", "report", "experiments", "cli"},
    "runs": {"compat", "train", "evaluate", "report", "experiments", "cli"},
    "compat": {"train", "evaluate", "report", "experiments", "cli"},
    "train": {"evaluate", "report", "experiments", "cli"},
    "evaluate": {"train", "report", "experiments", "cli"},
    "report": {"experiments", "cli"},
    "experiments": {"cli"},
}  # fmt: skip


def imported_parts(path: Path) -> set[str]:
    parts = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for name in names:
            if name.startswith("d2bc."):
                parts.add(name.split(".")[1])
    return parts


def test_no_module_imports_a_layer_above_it():
    violations = []
    for path in sorted(PACKAGE.rglob("*.py")):
        part = path.relative_to(PACKAGE).parts[0].removesuffix(".py")
        for imported in imported_parts(path) & FORBIDDEN.get(part, set()):
            violations.append(f"{path.relative_to(PACKAGE)} imports d2bc.{imported}")
    assert violations == []


def test_the_rule_sees_imports():
    assert "data" in imported_parts(PACKAGE / "policies" / "observation.py")


def test_the_compiled_chain_caches_where_this_user_can_write(tmp_path, monkeypatch):
    """numba's own choices (beside the module, the user's cache) where either is writable;
    a read-only install run by a user without a writable home gets a temporary folder, and
    an explicit NUMBA_CACHE_DIR is always kept."""
    from d2bc.policies.denoiser_cpu import numba_cache_dir

    module, home = tmp_path / "site" / "d2bc" / "policies", tmp_path / "home" / ".cache"
    module.mkdir(parents=True)
    home.parent.mkdir()
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    assert numba_cache_dir(module, home, lambda p: True) is None
    assert numba_cache_dir(module, home, lambda p: p == home.parent) is None  # home writable
    chosen = numba_cache_dir(module, home, lambda p: False)
    assert chosen is not None and chosen.name.startswith("d2bc-numba-")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    assert numba_cache_dir(module, home, lambda p: False) is None
