"""The benchmarks run, and compare their variants within interleaved rounds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import interleaved_seconds, round_ratio  # noqa: E402


def test_interleaved_rounds_call_every_variant_once_per_round_in_order():
    calls: list[str] = []
    fns = {name: (lambda name=name: calls.append(name)) for name in ("a", "b", "c")}
    times = interleaved_seconds(fns, __import__("torch").device("cpu"), rounds=3, warmup=1)
    assert calls == ["a", "b", "c"] * 4  # one warm-up round, then three timed ones
    assert {name: len(t) for name, t in times.items()} == {"a": 3, "b": 3, "c": 3}


def test_round_ratio_is_the_median_of_within_round_ratios():
    # A slow second round doubles both variants: the ratio within each round stays 2.
    times = {"slow": [2.0, 4.0, 2.2], "fast": [1.0, 2.0, 1.0]}
    assert round_ratio(times, "slow", "fast") == 2.0
    # The ratio of medians would be 2.2 / 1.0: not what a side-by-side comparison measures.


def test_inference_benchmark_prints_every_variant_and_ratio():
    result = subprocess.run(
        [sys.executable, "benchmarks/bench_inference.py", "--json", "--size", "24",
         "--steps", "5", "--repeats", "2", "--device", "cpu"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    ms = report["ms_per_action"]
    for name in ("mse_bc", "diffusion_bc_cached", "mse_bc_fp32", "diffusion_bc_fp32",
                 "sampling_only", "diffusion_bc_naive", "diffusion_bc_ddim5"):  # fmt: skip
        assert ms[name] > 0
    assert report["ratios"]["diffusion_bc_cached / mse_bc"] > 0
    assert report["config"]["rounds"] == 2 and report["config"]["T"] == 5
