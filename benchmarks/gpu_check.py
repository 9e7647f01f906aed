"""The paper-scale check for a GPU machine: one JSON object, at most about 8 minutes on one GPU.

1. inference: ms per action at batch 1 on the paper's 192x192x4 input (T = 20, and the CARLA
   presets' Diffusion-X M = 16), MSE-BC and Diffusion-BC, in fp32, in bf16 autocast with
   channels-last, and with torch.compile on top (CUDA graphs on a GPU: mode reduce-overhead);
2. training: samples/s of one optimiser step of each policy at batch 32 in the same variants;
3. loader: samples/s of the stacked-frame loader with pinned memory and non-blocking copies,
   and its ratio to the fastest training step (it must feed >= 5x);
4. end to end: one epoch of the route-conditioned paper preset (collect the expert route,
   train Diffusion-2BC, sweep the epoch-1 checkpoint over the preset's rollouts), timed.

    bash scripts/gpu_check.sh                          # on the GPU machine
    bash scripts/gpu_check.sh --device cpu --tiny      # the same code, in well under a minute

A variant that fails (a compiler missing, say) is reported with its error and the rest goes on.
Targets on an H100-class GPU (issue 14): training >= 5,000 samples/s, <= 2 ms per action at
batch 1, diffusion <= 1.3x MSE-BC.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
import traceback
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

from common import hardware, median_seconds, training_step
from d2bc.data.dataset import StackedFrameDataset
from d2bc.data.store import EpisodeStore, StoreSpec
from d2bc.policies import DiffusionConfig, PolicyConfig, build_policy

VARIANTS = ("fp32", "bf16_channels_last", "bf16_channels_last_compiled")


def policy_config(kind: str, size: int, tiny: bool, extra_steps: int = 0) -> PolicyConfig:
    config = PolicyConfig(kind=kind, obs_shape=(4, size, size), encoder_pool=max(1, size // 24),
                          diffusion=DiffusionConfig(num_steps=20, extra_steps=extra_steps))  # fmt: skip
    if tiny:
        config.encoder_channels, config.num_heads = (8, 16), 2
        config.mse_hidden, config.aux_hidden = (64,), (64,)
        config.diffusion.num_steps = 4
    return config


def prepared(config: PolicyConfig, device: torch.device, variant: str, inference: bool, tiny: bool):
    torch.manual_seed(0)
    policy = build_policy(config, for_inference=inference).to(device)
    if variant != "fp32":
        policy.use_channels_last()
    if variant.endswith("compiled"):
        # On a GPU: inductor with CUDA graphs. The tiny CPU smoke run traces with dynamo's eager
        # backend (no code generation, which takes minutes on a cold CPU cache).
        options: dict = {"mode": "reduce-overhead"} if device.type == "cuda" else {}
        if tiny and device.type == "cpu":
            options = {"backend": "eager"}
        for name in ("encoder", "denoiser", "head"):
            module = getattr(policy, name, None)
            if isinstance(module, torch.nn.Module):
                setattr(policy, name, torch.compile(module, **options))
    autocast = (
        torch.autocast(device.type, dtype=torch.bfloat16) if variant != "fp32" else nullcontext()
    )
    return policy, autocast


def attempt(fn, errors: dict, key: str):
    try:
        return fn()
    except Exception as exc:  # a variant this machine cannot run: say so, go on
        where = traceback.extract_tb(exc.__traceback__)[-1]
        message = (str(exc).splitlines() or [""])[0][:200]
        errors[key] = (
            f"{type(exc).__name__}: {message} ({Path(where.filename).name}:{where.lineno})"
        )
        return None


def inference(args, device: torch.device, errors: dict) -> dict:
    obs = torch.randint(0, 256, (1, 4, args.size, args.size), dtype=torch.uint8, device=device)
    result: dict = {}
    for variant in VARIANTS:
        for label, kind, extra in (("mse_bc", "mse_bc", 0), ("diffusion_bc", "diffusion_bc", 0),
                                   ("diffusion_bc_x16", "diffusion_bc", 16)):  # fmt: skip

            def measure(kind=kind, extra=extra, variant=variant) -> float:
                config = policy_config(kind, args.size, args.tiny, extra)
                policy, autocast = prepared(config, device, variant, True, args.tiny)
                policy.eval()
                gen = torch.Generator(device=device).manual_seed(0)
                with torch.no_grad(), autocast:
                    return 1e3 * median_seconds(lambda: policy.act(obs, 1, gen), device,
                                                args.repeats, 3)  # fmt: skip

            ms = attempt(measure, errors, f"inference/{variant}/{label}")
            if ms is not None:
                result[f"{variant}/{label}"] = round(ms, 3)
        if f"{variant}/mse_bc" in result and f"{variant}/diffusion_bc" in result:
            result[f"{variant}/diffusion_bc / mse_bc"] = round(
                result[f"{variant}/diffusion_bc"] / result[f"{variant}/mse_bc"], 3
            )
    return result


def training(args, device: torch.device, batch: dict, errors: dict) -> dict:
    result: dict = {}
    for variant in VARIANTS:
        for kind in ("mse_bc", "diffusion_bc", "diffusion_2bc"):

            def measure(kind=kind, variant=variant) -> float:
                config = policy_config(kind, args.size, args.tiny)
                policy, autocast = prepared(config, device, variant, False, args.tiny)
                step = training_step(policy, batch, autocast)
                return len(batch["action"]) / median_seconds(step, device, args.repeats, 3)

            rate = attempt(measure, errors, f"training/{variant}/{kind}")
            if rate is not None:
                result[f"{variant}/{kind}"] = round(rate, 1)
    return result


def loader(args, device: torch.device, store: EpisodeStore) -> tuple[dict, dict]:
    """Samples/s of whole epochs of batches, pinned and copied without blocking."""
    dataset = StackedFrameDataset(store, frame_stack=4)
    pin = device.type == "cuda"

    def epoch() -> dict:
        last: dict = {}
        for batch in dataset.batches(args.batch, torch.Generator().manual_seed(0)):
            obs = batch["obs"].pin_memory() if pin else batch["obs"]
            last = {"obs": obs.to(device, non_blocking=True),
                    "action": batch["action"].to(device, non_blocking=True)}  # fmt: skip
        return last

    seconds = median_seconds(epoch, device, 3, 1)
    first = next(dataset.batches(args.batch, torch.Generator().manual_seed(0)))
    batch = {k: v.to(device) for k, v in first.items()}
    return {"samples_per_s": round(len(dataset) / seconds, 1), "pinned": pin}, batch


def end_to_end(args, device: torch.device, out: Path) -> dict:
    """One epoch of carla-route/paper (tiny: 32 px, 4 denoising steps, short horizon)."""
    from d2bc.evaluate.sweep import RolloutLog, run_checkpoints, sweep
    from d2bc.experiments import driving
    from d2bc.experiments.carla_route import EXPERIMENT as ROUTE
    from d2bc.experiments.common import method_trainings, train_all
    from d2bc.experiments.protocol import Context

    data_dir = args.data_dir  # None: $D2BC_DATA_DIR, then the user cache
    overrides = ["train.epochs=1", "train.checkpoint_every=1", f"train.device={device}"]
    horizon, rollouts, steps = 3000, 10, None
    if args.tiny:
        overrides += ["policy.obs_shape=[4,32,32]", "policy.encoder_pool=1",
                      "policy.encoder_channels=[8,16]", "policy.num_heads=2",
                      "policy.aux_hidden=[64]", "policy.diffusion.num_steps=4",
                      "policy.diffusion.extra_steps=0"]  # fmt: skip
        horizon, rollouts, steps = 30, 2, 64
    exp = driving.DrivingPreset("carla-route/paper", trainings=1, horizon=horizon,
                                rollouts=rollouts, episode_steps=steps, samplers=False,
                                overrides=tuple(overrides))  # fmt: skip
    ctx = Context(out, "gpu-check", 0, data_dir, progress=False)
    timings = {}
    start = time.perf_counter()
    store = ROUTE.collect_stage(ctx, exp)
    timings["collect_s"] = time.perf_counter() - start
    plan = [t for t in method_trainings(exp.run_config, store, 1, 0)
            if t.config.policy.kind == "diffusion_2bc"]  # fmt: skip
    start = time.perf_counter()
    (run,) = train_all("gpu-check", out, plan, progress=False)
    timings["train_epoch_s"] = time.perf_counter() - start
    log = RolloutLog(out)
    start = time.perf_counter()
    evaluator = driving._Evaluator(ROUTE, exp, 0, data_dir, False)
    sweep(log, "sweep", run_checkpoints(run), ["Town01"], evaluator, progress=False)
    timings["sweep_one_checkpoint_s"] = time.perf_counter() - start
    rows = log.select("sweep")
    return {
        **{k: round(v, 2) for k, v in timings.items()},
        "train_samples": EpisodeStore.open(store).num_steps,
        "rollouts": len(rows),
        "rollout_steps": int(sum(r["steps"] for r in rows)),
        "policy_ms_per_step": rows[0]["policy_ms_per_step"] if rows else None,
        "horizon": horizon,
        "input": list(exp.run_config().policy.obs_shape),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--tiny", action="store_true", help="32 px, tiny models: a smoke run")
    parser.add_argument("--data-dir", help="CARLA maps and routes (default: $D2BC_DATA_DIR)")
    parser.add_argument("--skip-end-to-end", action="store_true")
    args = parser.parse_args()
    args.size = 32 if args.tiny else 192
    args.batch = 32
    args.repeats = 3 if args.tiny else 20
    device = torch.device(args.device)
    started = time.perf_counter()
    errors: dict[str, str] = {}
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        spec = StoreSpec("gpu-check-v0", (args.size, args.size), ("steer", "throttle"),
                         (-1.0, 0.0), (1.0, 1.0))  # fmt: skip
        store = EpisodeStore.create(Path(tmp) / "frames.zarr", spec)
        lengths = [100] * (2 if args.tiny else 19)  # the route preset's 1,900 pairs
        frames = rng.integers(0, 256, (sum(lengths), args.size, args.size), dtype=np.uint8)
        store.append_episodes(lengths, frames, rng.uniform(0, 1, (sum(lengths), 2)))
        feed, batch = loader(args, device, store)
        result: dict = {"hardware": hardware(device), "tiny": args.tiny,
                        "input": [4, args.size, args.size], "batch": args.batch}  # fmt: skip
        result["inference_ms_per_action"] = inference(args, device, errors)
        result["training_samples_per_s"] = training(args, device, batch, errors)
        rates = [v for v in result["training_samples_per_s"].values()]
        result["loader"] = {**feed, "loader / fastest training": round(
            feed["samples_per_s"] / max(rates), 1) if rates else None}  # fmt: skip
        if not args.skip_end_to_end:
            e2e = Path(tmp) / "route-e2e"

            def run_e2e() -> dict:
                with contextlib.redirect_stdout(sys.stderr):  # stdout holds the JSON alone
                    return end_to_end(args, device, e2e)

            result["end_to_end"] = attempt(run_e2e, errors, "end_to_end")
    result["errors"] = errors
    result["wall_s"] = round(time.perf_counter() - started, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
