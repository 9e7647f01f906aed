"""DistributedDataParallel training on CPU (gloo, 2 processes) against the single-process run.

Same global batch, same data order: with BatchNorm taken over the global batch, the two runs
compute the same mean gradient, so MSE-BC (no sampling noise) follows the single-process loss
curve up to floating-point summation order. Documented tolerance: 1e-4 relative per epoch,
2e-3 on the final policies' actions in [0, 1] (measured: 5e-4).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from d2bc.cli import main
from d2bc.data.store import EpisodeStore
from d2bc.envs.claw.dataset import collect_claw
from d2bc.policies import load_policy

SETTINGS = ["train.epochs=2", "train.batch_size=64", "train.device=cpu", "train.precision=fp32",
            "train.lr_schedule=fixed", "train.checkpoint_every=1", "policy.encoder_channels=[8,16]",
            "policy.mse_hidden=[64]", "policy.num_heads=2"]  # fmt: skip


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("claw") / "train.zarr"
    collect_claw(path, 200, seed=0, progress=False)
    return path


def command(store: Path | None, out: Path, *extra: str) -> list[str]:
    args = ["train"] + ([str(store), "--preset", "claw/quick"] if store else [])
    for setting in SETTINGS if store else []:
        args += ["--set", setting]
    return [*args, "--out", str(out), "--no-progress", *extra]


def two_processes(args: list[str]) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "d2bc", *args, "--nproc", "2"], env=env,
                            capture_output=True, text=True, timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]


def losses(run: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_two_processes_follow_the_single_process_run_and_resume_in_one(store, tmp_path):
    torch.set_num_threads(1)
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(command(store, one, "--policy", "mse_bc")) == 0
    two_processes(command(store, two, "--policy", "mse_bc"))
    np.testing.assert_allclose(losses(two), losses(one), rtol=1e-4)
    manifest = json.loads((two / "config.json").read_text())
    assert manifest["hardware"]["processes"] == 2
    # The policies act alike (weights themselves are no measure: a conv bias before BatchNorm
    # has a zero gradient up to rounding, which Adam scales to full-size steps).
    a, b = load_policy(one / "policy"), load_policy(two / "policy")  # loads in one process
    obs = torch.from_numpy(EpisodeStore.open(store).read("obs")[:32]).permute(0, 3, 1, 2)
    generator = torch.Generator().manual_seed(0)
    torch.testing.assert_close(b.act(obs, 1, generator), a.act(obs, 1, generator), atol=2e-3,
                               rtol=0)  # fmt: skip
    # Resume across a change of world size: the 2-process run continues in one process.
    assert main(command(None, two, "--resume", "--epochs", "3")) == 0
    assert main(command(None, one, "--resume", "--epochs", "3")) == 0
    np.testing.assert_allclose(losses(two), losses(one), rtol=1e-4)
    assert len(losses(two)) == 3


def test_a_diffusion_policy_trains_on_two_processes(store, tmp_path):
    run = tmp_path / "d2bc"
    two_processes(command(store, run, "--policy", "diffusion_2bc", "--set",
                          "policy.diffusion.num_steps=5"))  # fmt: skip
    assert len(losses(run)) == 2 and all(np.isfinite(losses(run)))
    assert load_policy(run / "policy").kind == "diffusion_2bc"
