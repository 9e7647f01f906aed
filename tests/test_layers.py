"""The package's import structure mirrors the data flow: no module imports a layer above it.

cli -> experiments -> report -> evaluate -> train -> compat -> runs, config -> envs -> policies
-> data              (errors, files, progress, hardware, typed: anywhere)
"""

from __future__ import annotations

import ast
import os
from pathlib import Path

import pytest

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
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine" / "numba"))
    assert numba_cache_dir(module, home, lambda p: p == tmp_path) is None  # creatable: kept
    unwritable = numba_cache_dir(module, home, lambda p: p != tmp_path)  # set, not writable
    assert unwritable is not None and unwritable.name.startswith("d2bc-numba-")


def test_an_unprivileged_user_with_an_unwritable_numba_cache_compiles(tmp_path):
    """As `nobody`, with NUMBA_CACHE_DIR set to a folder only root may write: the denoiser
    still compiles (numba used to die: "cannot cache function ...: no locator available").
    Skipped where this machine cannot run the interpreter as another user."""
    import shutil
    import subprocess
    import sys

    setpriv = shutil.which("setpriv")
    if setpriv is None or os.geteuid() != 0:
        pytest.skip("needs root and setpriv to run as nobody")
    as_nobody = [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"]
    probe = subprocess.run([*as_nobody, sys.executable, "-c", "import torch"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("nobody cannot run this interpreter and its packages here")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o755)
    code = ("from d2bc.policies import denoiser_cpu as d; import os; "
            "print(os.environ['NUMBA_CACHE_DIR'])")  # fmt: skip
    env = {**os.environ, "NUMBA_CACHE_DIR": str(locked), "HOME": "/nonexistent"}
    out = subprocess.run([*as_nobody, sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, cwd="/")  # fmt: skip
    assert out.returncode == 0, out.stderr[-1500:]
    assert "d2bc-numba-65534" in out.stdout
