"""Training throughput (samples/s) of the three policies and of the data loader.

One optimiser step per measurement at the paper's CARLA input (192x192x4, batch 32) by
default, in fp32 and, where `auto` picks it on this machine (a GPU, or a CPU with fast bf16),
in bf16 autocast with channels-last, plus the stacked-frame loader alone on an in-memory store
of the same frames. `--precision both` measures bf16 anyway (slow on an AVX2-only CPU, where
bf16 is emulated). Prints one JSON object.

    python benchmarks/bench_train.py --json [--size 96] [--batch 32] [--precision auto|both]
"""

from __future__ import annotations

import json
import tempfile
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

from common import benchmark_parser, hardware, median_seconds, training_step
from d2bc.data.dataset import StackedFrameDataset
from d2bc.data.store import EpisodeStore, StoreSpec
from d2bc.hardware import resolve_precision
from d2bc.policies import DiffusionConfig, PolicyConfig, build_policy


def step_fn(
    kind: str, size: int, batch: dict, device: torch.device, bf16: bool, channels_last: bool
):
    torch.manual_seed(0)
    config = PolicyConfig(
        kind=kind,
        obs_shape=(4, size, size),
        encoder_pool=max(1, size // 24),
        diffusion=DiffusionConfig(num_steps=20),
    )
    policy = build_policy(config).to(device)
    if channels_last:
        policy.use_channels_last()
    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else nullcontext()
    return training_step(policy, batch, autocast)


def main() -> None:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--precision", choices=("auto", "both"), default="auto",
                        help="auto: bf16 too only where train.precision=auto would use it")  # fmt: skip
    args = parser.parse_args()
    device = torch.device(args.device)
    variants = [("fp32", False, False)]
    if args.precision == "both" or resolve_precision("auto", device) is not None:
        variants.append(("bf16_channels_last", True, True))
    rng = np.random.default_rng(0)

    with tempfile.TemporaryDirectory() as tmp:
        spec = StoreSpec(
            "bench-v0", (args.size, args.size), ("steer", "throttle"), (-1.0, 0.0), (1.0, 1.0)
        )
        store = EpisodeStore.create(Path(tmp) / "bench.zarr", spec)
        lengths = [200] * 10
        frames = (rng.integers(0, 4, (sum(lengths), args.size, args.size)) * 60).astype(np.uint8)
        store.append_episodes(lengths, frames, rng.uniform(0, 1, (sum(lengths), 2)))
        dataset = StackedFrameDataset(store, frame_stack=4)
        gen = torch.Generator().manual_seed(0)

        def load() -> dict:
            out = dataset.get_batch(
                torch.randint(0, len(dataset), (args.batch,), generator=gen).numpy()
            )
            out["obs"] = out["obs"].to(device, non_blocking=True)
            return out

        samples_per_s = {"loader": args.batch / median_seconds(load, device, 50, 5)}
        batch = load()

    for precision, bf16, channels_last in variants:
        for kind in ("mse_bc", "diffusion_bc", "diffusion_2bc"):
            step = step_fn(kind, args.size, batch, device, bf16, channels_last)
            samples_per_s[f"{kind}/{precision}"] = args.batch / median_seconds(
                step, device, args.repeats, 2
            )

    fastest = max(v for k, v in samples_per_s.items() if k != "loader")
    measured = [name for name, _, _ in variants]
    ratios = {
        f"diffusion_2bc_step_time / mse_bc_step_time ({p})": round(
            samples_per_s[f"mse_bc/{p}"] / samples_per_s[f"diffusion_2bc/{p}"], 3
        )
        for p in measured
    }
    if "bf16_channels_last" in measured:
        ratios.update({
            f"bf16_channels_last speed-up ({k})": round(
                samples_per_s[f"{k}/bf16_channels_last"] / samples_per_s[f"{k}/fp32"], 2
            )
            for k in ("mse_bc", "diffusion_bc", "diffusion_2bc")
        })  # fmt: skip
    ratios["loader / fastest training step"] = round(samples_per_s["loader"] / fastest, 1)
    result = {
        "samples_per_s": {k: round(v, 1) for k, v in samples_per_s.items()},
        "ratios": ratios,
        "precision": measured,
        "config": {"input": [4, args.size, args.size], "batch": args.batch, "T": 20},
        "hardware": hardware(device),
    }
    print(json.dumps(result, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
