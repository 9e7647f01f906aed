"""Training logs users know: a console line per epoch, TensorBoard and Weights & Biases
(offline), and a logger that cannot start leaves nothing that blocks a retry."""

from __future__ import annotations

import importlib.util

import pytest

from d2bc.errors import D2BCError
from d2bc.train import train
from d2bc.train.loggers import epoch_line
from test_train import store_path, tiny_run  # noqa: F401  (the fixture)


def test_one_console_line_per_epoch_with_the_loss_terms(tmp_path, store_path, capsys):  # noqa: F811
    train(tiny_run(store_path, epochs=2), tmp_path / "run", progress=False)
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("epoch ")]
    assert [x.split()[1] for x in lines] == ["1/2", "2/2"]
    assert all("loss" in x and "(mse " in x and "dbc " in x and "alpha" in x for x in lines)
    row = {"epoch": 3, "loss": 0.6027, "mse": 0.2077, "dbc": 0.9448, "alpha": 0.464,
           "lr": 1e-3, "epoch_seconds": 22.52, "train_precision": "fp32"}  # fmt: skip
    assert epoch_line(row, 12) == ("epoch 3/12  loss 0.6027  (mse 0.2077, dbc 0.9448)  "
                                   "alpha 0.464  22.5 s")  # fmt: skip


def test_a_policy_without_alpha_prints_none(tmp_path, store_path, capsys):  # noqa: F811
    train(tiny_run(store_path, epochs=1, kind="mse_bc"), tmp_path / "run", progress=False)
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("epoch ")]
    assert len(lines) == 1 and "loss" in lines[0] and "alpha" not in lines[0]


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None, reason="no tensorboard")
def test_tensorboard_logs_every_epoch_and_survives_a_resume(tmp_path, store_path):  # noqa: F811
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    mse = {"kind": "mse_bc", "tensorboard": True}  # a fixed schedule: epochs may be extended
    train(tiny_run(store_path, epochs=2, **mse), run, progress=False)
    train(tiny_run(store_path, epochs=3, **mse), run, resume=True, progress=False)
    steps = []
    for events in sorted((run / "tensorboard").iterdir()):
        acc = EventAccumulator(str(events))
        acc.Reload()
        steps += [e.step for e in acc.Scalars("loss")]
    assert sorted(steps) == [1, 2, 3]


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None, reason="no wandb")
def test_weights_and_biases_offline_records_the_epochs(tmp_path, store_path, monkeypatch):  # noqa: F811
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "run"
    train(tiny_run(store_path, epochs=2, wandb=True), run, progress=False)
    offline = list((run / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(offline) == 1 and offline[0].stat().st_size > 0
    # WANDB_DIR, where set, is followed: W&B's files go there, not into the run folder
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "elsewhere"))
    train(tiny_run(store_path, epochs=1, wandb=True), tmp_path / "run2", progress=False)
    assert list((tmp_path / "elsewhere" / "wandb").glob("offline-run-*/run-*.wandb"))
    assert not (tmp_path / "run2" / "wandb").exists()


def test_a_logger_that_cannot_start_leaves_nothing_behind(tmp_path, store_path, monkeypatch):  # noqa: F811
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "tensorboard" else real(name, *a))  # fmt: skip
    run = tmp_path / "run"
    with pytest.raises(
        D2BCError, match=r"needs the tensorboard package: pip install 'd2bc\[tensorboard\]'"
    ):
        train(tiny_run(store_path, epochs=1, tensorboard=True), run, progress=False)
    assert not run.exists()
    monkeypatch.undo()
    train(tiny_run(store_path, epochs=1), run, progress=False)  # the retry, without it
    assert (run / "policy").is_dir()


def test_a_logger_failing_at_start_lets_the_retry_start_over(tmp_path, store_path, monkeypatch):  # noqa: F811
    """W&B unreachable (its init raises): the folder holds the manifest but no epoch; the
    retry without the logger starts the same run over instead of refusing the folder."""
    from d2bc.train import loggers

    def unreachable(self, *args, **kwargs):
        raise ConnectionError("wandb.init: network is unreachable")

    monkeypatch.setattr(loggers.Loggers, "__init__", unreachable)
    run = tmp_path / "run"
    with pytest.raises(ConnectionError):
        train(tiny_run(store_path, epochs=1, tensorboard=True), run, progress=False)
    assert (run / "config.json").is_file()
    monkeypatch.undo()
    train(tiny_run(store_path, epochs=1), run, progress=False)
    assert (run / "policy").is_dir()
