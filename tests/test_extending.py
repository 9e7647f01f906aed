"""Extending d2bc: a policy written and registered here, in the test file alone, is trained,
saved, loaded, evaluated and reported by the package's own experiment code."""

from __future__ import annotations

import torch
from torch import nn

from d2bc.policies import Policy, load_policy, method_order, policy_kinds
from d2bc.policies.registry import _REGISTRY
from test_claw import run_tiny


class NearestCornerPolicy(Policy):
    """A toy: one linear layer on the shared encoder's features, trained by regression."""

    kind, name = "nearest_corner", "Nearest-Corner"
    deterministic = True

    def __init__(self, config, normalizer=None) -> None:
        super().__init__(config, normalizer)
        self.head = nn.Linear(config.feature_dim, config.action_dim)

    def loss_from_features(self, features, target, alpha):
        loss = (self.head(features) - target).square().sum(-1).mean()
        return {"loss": loss}

    def sample_from_features(self, features, num_samples, generator):
        return self.head(features).unsqueeze(1).expand(-1, num_samples, -1)


def test_a_policy_registered_in_a_test_file_runs_through_an_experiment(tmp_path, monkeypatch):
    monkeypatch.setitem(_REGISTRY, NearestCornerPolicy.kind, NearestCornerPolicy)
    assert policy_kinds()[-1] == "nearest_corner" and method_order()[-1] == "Nearest-Corner"
    rows = run_tiny(tmp_path / "claw", monkeypatch)
    toy = [r for r in rows if r["method"] == "Nearest-Corner"]
    assert [r["data_fraction"] for r in toy] == ["1.0", "0.9"]  # trained on both fractions
    assert float(toy[0]["mean_distance"]) >= 0
    policy = load_policy(tmp_path / "claw" / "runs" / "nearest-corner-100" / "policy")
    assert isinstance(policy, NearestCornerPolicy)
    assert policy.act(torch.zeros(1, 3, 32, 32, dtype=torch.uint8)).shape == (1, 1, 2)
    report = (tmp_path / "claw" / "results.md").read_text()
    assert "| Nearest-Corner | 100% |" in report


def test_the_command_line_finds_a_policy_named_in_d2bc_plugins(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    from conftest import make_store

    make_store(tmp_path / "s.zarr")
    tests = Path(__file__).parent
    (tmp_path / "toy_plugin.py").write_text(
        f"import sys\nsys.path.insert(0, {str(tests)!r})\n"
        "from test_extending import NearestCornerPolicy\n"
        "from d2bc.policies import register_policy\n"
        "register_policy(NearestCornerPolicy)\n"
    )
    env = {**os.environ, "D2BC_PLUGINS": "toy_plugin", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}  # fmt: skip
    command = [sys.executable, "-m", "d2bc.cli", "train", str(tmp_path / "s.zarr"), "--out",
               str(tmp_path / "run"), "--preset", "claw/quick", "--policy", "nearest_corner",
               "--epochs", "1", "--set",
               "data.frame_stack=1", "--set", "data.grayscale=true", "--no-progress"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "trained nearest_corner for 1 epochs" in result.stdout
