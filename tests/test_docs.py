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


def _python_blocks(page: Path, heading: str) -> list[str]:
    """The ```python blocks under one `## heading` of a page."""
    text = page.read_text().split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", text, re.S)


def test_the_readme_python_example_drives_a_saved_policy_through_the_gymnasium_env(
    tmp_path, capsys
):
    """The README's example, run as written but for the policy's path (a saved, untrained
    policy with the quick presets' input) and fewer steps."""
    from dataclasses import replace

    import numpy as np

    from conftest import driving_data_or_skip, tiny_policy_config
    from d2bc.policies import build_policy, save_policy
    from d2bc.policies.observation import ObservationSpec

    driving_data_or_skip()
    (example,) = _python_blocks(ROOT / "README.md", "Use a trained policy in Python")
    config = replace(tiny_policy_config("diffusion_2bc", channels=4, size=32), action_dim=2,
                     action_low=(-1.0, 0.0), action_high=(1.0, 1.0),
                     action_names=("steer", "throttle"))  # fmt: skip
    env_id = "d2bc/BEVDriving-Town01-RouteFree-v0"
    save_policy(build_policy(config), tmp_path / "policy",
                observation=ObservationSpec(4, True, "current", env_id, (4, 32, 32)))  # fmt: skip
    assert '"runs/my-run"' in example and "range(300)" in example
    code = example.replace('"runs/my-run"', repr(str(tmp_path / "policy")))
    scope: dict = {}
    exec(compile(code.replace("range(300)", "range(8)"), "README.md", "exec"), scope)
    assert scope["step"] == 7 and scope["action"].shape == (2,)
    assert scope["action"].dtype == np.float32 and 0.0 <= scope["action"][1] <= 1.0
    assert capsys.readouterr().out.startswith("7 None")
    # the same seed and observations give the same actions; a wrong frame is refused
    policy, obs = scope["policy"], scope["obs"]
    policy.reset(seed=3)
    first = policy.select_action(obs)
    policy.reset(seed=3)
    np.testing.assert_array_equal(policy.select_action(obs), first)
    from d2bc.errors import D2BCError

    with pytest.raises(D2BCError, match=r"shape \(32, 32, 2\) and dtype uint8; this policy takes"):
        policy.select_action(obs[..., :2])
    with pytest.raises(D2BCError, match="dtype float32"):
        policy.select_action(obs.astype(np.float32))
    with pytest.raises(D2BCError, match="is a list"):
        policy.select_action(obs.tolist())
