"""scripts/gpu_check.sh, run the way a CPU-only machine can: --device cpu --tiny."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from conftest import find_driving_data

ROOT = Path(__file__).resolve().parents[1]
_FOUND, _REASON = find_driving_data()


@pytest.mark.skipif(_FOUND is None, reason=_REASON)
def test_gpu_check_runs_on_cpu_tiny_and_prints_one_json_object():
    result = subprocess.run(
        ["bash", "scripts/gpu_check.sh", "--device", "cpu", "--tiny", "--data-dir", str(_FOUND)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)  # stdout is the JSON object alone
    assert report["errors"] == {} and report["hardware"]["device"] == "cpu"
    for variant in ("fp32", "bf16_channels_last", "bf16_channels_last_compiled"):
        for kind in ("mse_bc", "diffusion_bc", "diffusion_bc_x16"):
            assert report["inference_ms_per_action"][f"{variant}/{kind}"] > 0
        for kind in ("mse_bc", "diffusion_bc", "diffusion_2bc"):
            assert report["training_samples_per_s"][f"{variant}/{kind}"] > 0
    assert report["loader"]["loader / fastest training"] > 0
    e2e = report["end_to_end"]
    assert e2e["rollouts"] == 2 and 0 < e2e["rollout_steps"] <= 2 * e2e["horizon"]
    assert e2e["train_samples"] == 64
