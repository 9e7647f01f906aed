"""One writer per folder: a second d2bc process that would write a folder in use is refused,
naming the holder, and the holder's work is left whole (fault injection with real processes)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import make_store
from d2bc.cli import main
from d2bc.errors import D2BCError
from d2bc.files import WRITER, one_writer

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _train_argv(store: Path, out: Path, seed: int, epochs: int = 2) -> list[str]:
    return [sys.executable, "-m", "d2bc.cli", "train", str(store), "--out", str(out),
            "--preset", "claw/quick", "--seed", str(seed), "--epochs", str(epochs),
            "--set", "data.frame_stack=2",
            "--set", "train.batch_size=4", "--set", "train.device=cpu", "--no-progress"]  # fmt: skip


def _wait_for(path: Path, proc: subprocess.Popen, seconds: float = 120.0) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def _hold(folder: Path) -> subprocess.Popen:
    """Another process that holds `folder` until killed."""
    code = ("import sys, time; from pathlib import Path; from d2bc.files import one_writer\n"
            "with one_writer(Path(sys.argv[1])): time.sleep(600)")  # fmt: skip
    return subprocess.Popen([sys.executable, "-c", code, str(folder)], env=ENV)


def test_a_second_trainer_on_a_folder_in_use_is_refused_and_names_the_holder(tmp_path):
    make_store(tmp_path / "store.zarr", episode_lengths=(6, 5, 7))
    out = tmp_path / "run"
    # 10 epochs: the holder must still be training when the poll below sees its claim.
    first = subprocess.Popen(_train_argv(tmp_path / "store.zarr", out, seed=1, epochs=10), env=ENV,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        _wait_for(out / WRITER, first)
        first.send_signal(signal.SIGSTOP)  # frozen while holding the folder
        second = subprocess.run(_train_argv(tmp_path / "store.zarr", out, seed=2), env=ENV,
                                capture_output=True, text=True, timeout=300)  # fmt: skip
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    lines = second.stderr.strip().splitlines()
    assert second.returncode == 2 and len(lines) == 1, second.stderr
    assert "another d2bc process is writing this folder" in lines[0]
    assert f"pid {first.pid}" in lines[0] and "--seed 1" in lines[0]
    config = json.loads((out / "config.json").read_text())
    assert config["run"]["train"]["seed"] == 1  # the holder's run, whole
    assert not (out / WRITER).exists()  # released
    check = subprocess.run([sys.executable, "-m", "d2bc.cli", "info", str(out), "--check"],
                           env=ENV, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert check.returncode == 0, check.stderr


def test_two_trainers_started_together_leave_one_whole_run(tmp_path):
    make_store(tmp_path / "store.zarr", episode_lengths=(6, 5, 7))
    out = tmp_path / "run"
    procs = [subprocess.Popen(_train_argv(tmp_path / "store.zarr", out, seed=s), env=ENV,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for s in (1, 2)]  # fmt: skip
    results = [(p.wait(timeout=300), p.communicate()[1]) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    winner = 1 + [code for code, _ in results].index(0)
    refusal = next(err for code, err in results if code == 2).strip().splitlines()
    assert len(refusal) == 1 and (
        "another d2bc process is writing" in refusal[0]
        or "already holds a training run" in refusal[0]
    ), refusal
    config = json.loads((out / "config.json").read_text())
    assert config["run"]["train"]["seed"] == winner
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [row["epoch"] for row in rows] == [1, 2]  # one run's rows, not two runs interleaved


def test_a_stage_refuses_a_folder_another_process_writes_before_any_work(tmp_path, capsys):
    out = tmp_path / "out"
    holder = _hold(out)
    try:
        _wait_for(out / WRITER, holder)
        assert main(["reproduce", "claw", "--preset", "quick", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "another d2bc process is writing this folder" in err[0], err
        assert sorted(p.name for p in out.iterdir()) == [WRITER]  # nothing written
    finally:
        holder.kill()
        holder.wait()


def test_holds_nest_in_one_process_and_a_dead_holder_blocks_nobody(tmp_path):
    folder = tmp_path / "new"
    with one_writer(folder), one_writer(folder):  # reproduce holds OUT, its stages again
        assert (folder / WRITER).exists()
    assert not folder.exists()  # created by the hold and left empty: removed
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / WRITER).write_text('{"pid": 1, "host": "gone", "command": "d2bc train"}')  # stale
    with one_writer(kept):
        (kept / "result").write_text("x")
    assert sorted(p.name for p in kept.iterdir()) == ["result"]


def test_a_refused_hold_raises_the_one_line_error(tmp_path):
    folder = tmp_path / "f"
    holder = _hold(folder)
    try:
        _wait_for(folder / WRITER, holder)
        with pytest.raises(D2BCError, match=f"pid {holder.pid} on "), one_writer(folder):
            pass
    finally:
        holder.kill()
        holder.wait()
