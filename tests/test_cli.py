"""The command line: every command documents itself; unknown experiments are refused clearly."""

from __future__ import annotations

import pytest

from d2bc.cli import main


@pytest.mark.parametrize("command", ["train", "info", "collect", "evaluate", "report", "reproduce"])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "usage: d2bc" in capsys.readouterr().out


def test_unknown_experiment(tmp_path, capsys):
    assert main(["reproduce", "carla-moon", "--out", str(tmp_path)]) == 2
    assert "experiment 'carla-moon' is unknown: expected one of ['claw']" in capsys.readouterr().err


def test_info_on_something_else(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    assert main(["info", str(tmp_path)]) == 2
    assert "not an episode store, policy or run folder" in capsys.readouterr().err
