"""Timing helpers shared by the benchmarks: warm up, then the median of repeated runs."""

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
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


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
