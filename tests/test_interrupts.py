"""Interrupts say the truth: SIGINT and SIGTERM keep finished work and name how to go on."""

from __future__ import annotations

import os
import signal

import pytest

from d2bc import cli


@pytest.mark.parametrize(
    ("command", "raise_it", "code", "words"),
    [
        ("train", lambda: (_ for _ in ()).throw(KeyboardInterrupt), 130, "interrupted"),
        ("reproduce", lambda: os.kill(os.getpid(), signal.SIGTERM), 143, "terminated"),
        ("evaluate", lambda: os.kill(os.getpid(), signal.SIGTERM), 143, "terminated"),
    ],
)
def test_interrupts_keep_work_and_say_how_to_continue(monkeypatch, capsys, command, raise_it,
                                                      code, words):  # fmt: skip
    argv = {
        "train": ["train", "--out", "x", "--resume"],
        "reproduce": ["reproduce", "claw", "--out", "x"],
        "evaluate": ["evaluate", "claw", "run", "--out", "x"],
    }[command]
    parser = cli.build_parser()
    args = parser.parse_args(argv)

    def stop(_args):
        raise_it()
        return 0

    monkeypatch.setattr(cli, "build_parser", lambda: _Fixed(parser, stop))
    assert cli.main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0] and "finished work is kept" in err[0]
    if command == "train":
        assert "--resume" in err[0]
    else:
        assert "--resume" not in err[0] and "same command again" in err[0]
    assert signal.getsignal(signal.SIGTERM) is not cli._terminate  # restored afterwards
    assert args.command == command


class _Fixed:
    """The real parser, with the command's work replaced by `func`."""

    def __init__(self, parser, func):
        self.parser, self.func = parser, func

    def parse_args(self, argv):
        args = self.parser.parse_args(argv)
        args.func = self.func
        return args
