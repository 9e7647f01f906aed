"""The command line: every command documents itself; unknown experiments are refused clearly."""

from __future__ import annotations

import importlib
import sys

import pytest

from d2bc.cli import main
from d2bc.experiments import EXPERIMENTS, load_experiment, run_presets


@pytest.mark.parametrize(
    "command", ["train", "info", "drive", "teleop", "collect", "evaluate", "report", "reproduce"]
)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "usage: d2bc" in capsys.readouterr().out


def test_unknown_experiment(tmp_path, capsys):
    assert main(["reproduce", "carla-moon", "--out", str(tmp_path)]) == 2
    expected = "['carla-free', 'carla-route', 'carracing', 'claw', 'claw-alpha']"
    assert (
        f"experiment 'carla-moon' is unknown: expected one of {expected}" in capsys.readouterr().err
    )


@pytest.mark.parametrize("experiment", ["carla-free", "carla-route", "carracing", "claw"])
def test_unknown_preset_is_refused_before_any_work(experiment, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["reproduce", experiment, "--preset", "huge", "--out", str(out)]) == 2
    presets = {
        "claw": "['paper', 'quick', 'quick-90', 'quick-flow']",
        "carracing": "['paper', 'quick']",
        "carla-free": "['medium', 'paper', 'quick', 'quick-ablation', 'quick-ablation-core', 'quick-authors-palette', 'quick-flow', 'study', 'study-recovery']",
        "carla-route": "['medium', 'paper', 'quick', 'recovery-pilot', 'recovery-quick', 'study-pilot']",
    }.get(experiment, "['medium', 'paper', 'quick']")
    assert f"{experiment} preset 'huge' is unknown: expected one of {presets}" in (
        capsys.readouterr().err
    )
    assert not (out / "data").exists()


def test_info_on_something_else(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    assert main(["info", str(tmp_path)]) == 2
    assert "not an episode store, policy or run folder" in capsys.readouterr().err


def test_each_experiment_owns_the_run_configurations_its_presets_train():
    for name, module in EXPERIMENTS.items():
        runs = importlib.import_module(module).RUNS
        assert runs and all(key.startswith(f"{name}/") for key in runs)
        for preset in load_experiment(name).presets.values():
            assert preset.run_preset in runs  # no preset trains another experiment's runs
            preset.run_config().validate()
    from d2bc.experiments import RUN_PRESET_MODULES

    assert set(run_presets()) == {k for m in RUN_PRESET_MODULES.values()
                                  for k in importlib.import_module(m).RUNS}  # fmt: skip
    assert {k for k in run_presets() if k.startswith("imported/")} == {"imported/paper",
                                                                        "imported/quick"}  # fmt: skip


@pytest.mark.parametrize("command", ["reproduce", "train", "probe"])
def test_help_lists_every_preset(command, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["d2bc", command, "--help"])
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = "".join(capsys.readouterr().out.split())  # argparse wraps lines, even inside names
    if command == "train":
        wanted = list(run_presets())
    else:
        wanted = [f"{name}: {', '.join(load_experiment(name).presets)}" for name in EXPERIMENTS]
    missing = [w for w in wanted if "".join(w.split()) not in text]
    assert not missing, f"`d2bc {command} --help` does not list {missing}"


def test_a_flag_and_a_set_of_the_same_field_must_agree(tmp_path, capsys):
    store = tmp_path / "missing.zarr"
    argv = ["train", str(store), "--preset", "claw/quick", "--out", str(tmp_path / "run"),
            "--policy", "mse_bc", "--set", "policy.kind=flow_2bc"]  # fmt: skip
    assert main(argv) == 2
    assert "--policy mse_bc and --set policy.kind=flow_2bc disagree" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_batch_needs_at_least_one_sample(tmp_path, capsys):
    argv = ["train", str(tmp_path / "s.zarr"), "--preset", "claw/quick", "--out",
            str(tmp_path / "run"), "--set", "train.batch_size=-5"]  # fmt: skip
    assert main(argv) == 2
    assert "train.batch_size = -5 is invalid: expected an integer >= 1" in capsys.readouterr().err


def test_the_help_names_are_the_registries():
    """`d2bc.names` lists what the help prints without importing it: it must be what the
    registries hold (a new policy or preset is added there too)."""
    from d2bc import names
    from d2bc.policies import policy_kinds

    assert set(names.POLICY_KINDS) <= set(policy_kinds())
    assert sorted(names.RUN_PRESETS) == sorted(run_presets())
    assert {n: tuple(load_experiment(n).presets) for n in EXPERIMENTS} == names.EXPERIMENT_PRESETS


@pytest.mark.parametrize("command", ["train", "collect", "reproduce", "probe"])
def test_a_subcommands_help_imports_no_torch(command):
    import subprocess

    code = ("import sys; sys.argv = ['d2bc', '" + command + "', '--help']\n"
            "from d2bc.cli import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            "print('torch' in sys.modules, 'd2bc.experiments.claw' in sys.modules)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False False", out.stdout[-300:]
