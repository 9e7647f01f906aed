"""Driving checkpoint sweeps on a local Ray instance: the same rows as in process, and a worker
that dies mid-sweep costs nothing (its task is retried; every rollout is recorded once)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
import ray
import torch

from conftest import find_driving_data
from d2bc.evaluate.executors import RayExecutor
from d2bc.evaluate.sweep import Checkpoint, RolloutLog, sweep
from d2bc.experiments import driving
from d2bc.experiments.carla_free import EXPERIMENT as FREE
from d2bc.policies import PolicyConfig, build_policy
from d2bc.policies.io import save_policy
from d2bc.policies.observation import ObservationSpec

_FOUND, _REASON = find_driving_data()
pytestmark = pytest.mark.skipif(_FOUND is None, reason=_REASON)
DATA = str(_FOUND)
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the test's evaluator class

PRESET = driving.DrivingPreset("carla-free/quick", trainings=1, horizon=25, rollouts=2)
COMPARED = ("run", "epoch", "town", "rollout", "distance_m", "steps", "ending", "steer_jitter",
            "end_x", "end_y", "fingerprint")  # fmt: skip


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> list[Checkpoint]:
    """Three real (untrained) route-free policies, one of them stochastic."""
    root = tmp_path_factory.mktemp("checkpoints")
    spec = ObservationSpec(4, True, "current", "d2bc/BEVDriving-Town01-RouteFree-v0", (4, 32, 32))
    found = []
    for epoch, kind in enumerate(("mse_bc", "diffusion_bc", "mse_bc"), start=1):
        torch.manual_seed(epoch)
        config = PolicyConfig(kind=kind, obs_shape=(4, 32, 32), encoder_channels=(8, 16),
                              encoder_pool=2, mse_hidden=(32,), num_heads=2)  # fmt: skip
        config.diffusion.num_steps = 4
        path = save_policy(build_policy(config).eval(), root / f"epoch_{epoch:04d}", {"epoch": epoch},
                           spec)  # fmt: skip
        found.append(Checkpoint("M", "m-0", epoch, path))
    return found


class DiesOnce(driving._Evaluator):
    """Kills its own worker process the first time it reaches epoch 2 (a node lost mid-task)."""

    marker: Path

    def __call__(self, ckpt, town):
        if ckpt.epoch == 2 and not self.marker.exists():
            self.marker.write_text(str(os.getpid()))
            os._exit(1)
        return super().__call__(ckpt, town)


def run_sweep(out: Path, checkpoints, evaluator, executor=None) -> list[dict]:
    log = RolloutLog(out)
    sweep(log, "sweep", checkpoints, ["Town01"], evaluator, progress=False, executor=executor)
    return sorted(RolloutLog(out).rows, key=lambda r: (r["epoch"], r["rollout"]))


def compared(rows: list[dict]) -> list[tuple]:
    return [tuple(r[k] for k in COMPARED) for r in rows]


@pytest.fixture
def one_thread():
    """As each Ray worker (CPU kernels round by thread count); restored for later tests."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_a_ray_sweep_equals_the_in_process_sweep_and_survives_a_dead_worker(
    tmp_path, checkpoints, local_ray, one_thread
):
    evaluator = driving._Evaluator(FREE, PRESET, 0, DATA, False)
    local = run_sweep(tmp_path / "local", checkpoints, evaluator)
    assert len(local) == 6 and len({r["epoch"] for r in local}) == 3

    on_ray = run_sweep(tmp_path / "ray", checkpoints, evaluator, RayExecutor(workers=2))
    assert compared(on_ray) == compared(local)
    for a, b in zip(on_ray, local, strict=True):  # trajectories too, bit for bit
        ta = np.load(tmp_path / "ray" / a["trajectory"].split("#")[0])
        tb = np.load(tmp_path / "local" / b["trajectory"].split("#")[0])
        np.testing.assert_array_equal(
            ta[a["trajectory"].split("#")[1]], tb[b["trajectory"].split("#")[1]]
        )

    dies = DiesOnce(FREE, PRESET, 0, DATA, False)
    dies.marker = tmp_path / "killed.pid"
    survived = run_sweep(tmp_path / "dies", checkpoints, dies, RayExecutor(workers=2))
    assert dies.marker.exists()  # a worker really died
    assert compared(survived) == compared(local)  # every rollout exactly once
    lines = (tmp_path / "dies" / "rollouts.jsonl").read_text().splitlines()
    assert len(lines) == 6
    # Rerun: the log already holds everything, nothing is evaluated or appended again.
    again = run_sweep(tmp_path / "dies", checkpoints, dies, RayExecutor(workers=2))
    assert compared(again) == compared(local)
    assert len((tmp_path / "dies" / "rollouts.jsonl").read_text().splitlines()) == 6


def test_a_worker_that_dies_past_its_retries_is_a_clear_error_and_keeps_finished_rows(
    tmp_path, checkpoints, local_ray
):
    from d2bc.errors import D2BCError

    dies = DiesOnce(FREE, PRESET, 0, DATA, False)
    dies.marker = tmp_path / "killed.pid"
    with pytest.raises(D2BCError, match=r"worker died more than 0 times.*rerun to resume"):
        run_sweep(tmp_path / "out", checkpoints, dies, RayExecutor(workers=1, max_retries=0))
    kept = RolloutLog(tmp_path / "out").rows
    assert {r["epoch"] for r in kept} <= {1, 3} and all(r["of"] == 2 for r in kept)
    resumed = run_sweep(tmp_path / "out", checkpoints, dies, RayExecutor(workers=1))
    assert sorted({r["epoch"] for r in resumed}) == [1, 2, 3] and len(resumed) == 6
