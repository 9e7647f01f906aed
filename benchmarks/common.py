"""Timing helpers shared by the benchmarks: warm up, then the median of repeated runs, or of
rounds that interleave the variants being compared."""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from d2bc.hardware import describe


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_seconds(
    fn: Callable[[], object], device: torch.device, repeats: int, warmup: int
) -> float:
    """Median seconds per call of one function (a round of one variant)."""
    return statistics.median(interleaved_seconds({"fn": fn}, device, repeats, warmup)["fn"])


def interleaved_seconds(
    fns: dict[str, Callable[[], object]], device: torch.device, rounds: int, warmup: int
) -> dict[str, list[float]]:
    """Seconds per call of every variant, each called once per round for `rounds` rounds.

    On a shared machine the speed drifts over seconds; running the variants back to back puts
    each in its own stretch of it. Interleaved, a round's variants share the same stretch, so
    the ratio within a round compares them side by side (see `round_ratio`).
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    sync(device)
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            sync(device)
            times[name].append(time.perf_counter() - start)
    return times


def round_ratio(times: dict[str, list[float]], numerator: str, denominator: str) -> float:
    """The median over rounds of numerator / denominator within each round."""
    pairs = zip(times[numerator], times[denominator], strict=True)
    return statistics.median(a / b for a, b in pairs)


def training_step(policy: torch.nn.Module, batch: dict, autocast) -> Callable[[], None]:
    """One Adam step of `policy` on `batch` under `autocast` (a context manager)."""
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4)

    def step() -> None:
        with autocast:
            loss = policy.loss(batch, 0.3)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def hardware(device: torch.device) -> dict[str, object]:
    return {"device": str(device), "name": describe(device), "torch": torch.__version__}


def benchmark_parser(doc: str | None, size: int = 192) -> argparse.ArgumentParser:
    """The flags every benchmark shares: --json, --size, --device."""
    parser = argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", action="store_true", help="print only the JSON object")
    parser.add_argument("--size", type=int, default=size, help="input / BEV side in pixels")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    return parser
