"""Milliseconds per action at batch 1 (paper CARLA policy: 192x192x4 input, T = 20).

Compares MSE-BC, Diffusion-BC as d2bc runs it (encoder once per action, observation and time
tokens cached, fused attention weights, on a CPU the NumPy denoising step), the same with
PyTorch's denoising step, the reference implementation's way (encoder recomputed at every
denoising step), and DDIM with 5 steps; `sampling_only` is the denoising loop alone from given
features. The `_fp32` rows run the encoder in fp32 where the default (`auto`) picks bf16; the
`_unfolded` rows run the encoder's BatchNorm layers on their own instead of folded into the
convolutions.
The variants run interleaved, one call each per round: every ratio is the median over rounds
of the ratio within a round, so a shared machine's drift cancels in it. Prints one JSON object.

    python benchmarks/bench_inference.py --json
"""

from __future__ import annotations

import contextlib
import json
import statistics

import torch

from common import benchmark_parser, hardware, interleaved_seconds, round_ratio
from d2bc.hardware import precision_name
from d2bc.policies import DiffusionConfig, PolicyConfig, build_policy
from d2bc.policies.denoiser_cpu import torch_steps_only
from d2bc.policies.encoder import unfolded_batch_norm


def naive_act(policy, obs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """The reference loop: every denoising step runs the whole network, encoder included."""
    schedule = policy.schedule
    x = policy.prepare_obs(obs)
    shape = (obs.shape[0], policy.config.action_dim)
    sample = torch.randn(shape, generator=generator, device=x.device)
    indices, rows = schedule.reverse_steps(policy.config.diffusion)
    for i, row in zip(indices, rows.to(x.device), strict=True):
        features = policy.encoder(x)
        index = torch.full((obs.shape[0],), i, device=x.device)
        eps = policy.denoiser(features, sample, schedule.time_input(index))
        noise = torch.randn(shape, generator=generator, device=x.device)
        sample = schedule.reverse_step(sample, eps, row, noise)
    return sample


@contextlib.contextmanager
def fp32_encoders(*policies):
    """The policies with `inference_precision` fp32, then as they were."""
    before = [p.config.inference_precision for p in policies]
    for p in policies:
        p.config.inference_precision = "fp32"
    try:
        yield
    finally:
        for p, precision in zip(policies, before, strict=True):
            p.config.inference_precision = precision


def main() -> None:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--steps", type=int, default=20, help="diffusion steps T")
    parser.add_argument("--repeats", type=int, default=20, help="rounds")
    parser.add_argument("--batch", type=int, default=1, help="observations per call")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    pool = max(1, args.size // 24)
    obs = torch.randint(
        0, 256, (args.batch, 4, args.size, args.size), dtype=torch.uint8, device=device
    )

    def make(kind: str, **diffusion) -> torch.nn.Module:
        config = PolicyConfig(
            kind=kind,
            obs_shape=(4, args.size, args.size),
            encoder_pool=pool,
            diffusion=DiffusionConfig(num_steps=args.steps, **diffusion),
        )
        return build_policy(config, for_inference=True).to(device).use_channels_last().eval()

    mse, dbc, ddim = (
        make("mse_bc"),
        make("diffusion_bc"),
        make("diffusion_bc", sampler="ddim", ddim_steps=5),
    )
    ddim.load_state_dict(dbc.state_dict())
    gen = torch.Generator(device=device).manual_seed(0)
    with torch.no_grad():
        features = dbc.encoder(dbc.prepare_obs(obs))

    def within(context, fn):
        """`fn` run inside a fresh `context()` at every call (each is a flag, cheap to set)."""

        def call():
            with context():
                return fn()

        return call

    def mse_act():
        return mse.act(obs)

    def dbc_act():
        return dbc.act(obs, 1, gen)

    def sampling():
        return dbc.sample_from_features(features, 1, gen)

    variants = {
        "mse_bc": mse_act,
        "diffusion_bc_cached": dbc_act,
        "mse_bc_fp32": within(lambda: fp32_encoders(mse), mse_act),
        "diffusion_bc_fp32": within(lambda: fp32_encoders(dbc), dbc_act),
        "mse_bc_unfolded": within(unfolded_batch_norm, mse_act),
        "diffusion_bc_unfolded": within(unfolded_batch_norm, dbc_act),
        "diffusion_bc_torch_steps": within(torch_steps_only, dbc_act),
        "sampling_only": sampling,
        "sampling_only_torch_steps": within(torch_steps_only, sampling),
        "diffusion_bc_ddim5": lambda: ddim.act(obs, 1, gen),
    }
    with torch.no_grad():
        times = interleaved_seconds(variants, device, args.repeats, 3)
        # The reference loop costs about 20 actions: fewer rounds, each beside a cached action.
        naive = interleaved_seconds(
            {"diffusion_bc_naive": lambda: naive_act(dbc, obs, gen), "cached": dbc_act},
            device,
            max(3, args.repeats // 5),
            1,
        )
    ms = {name: statistics.median(t) * 1e3 for name, t in times.items()}
    ms["diffusion_bc_naive"] = statistics.median(naive["diffusion_bc_naive"]) * 1e3
    pairs = [
        ("diffusion_bc_cached", "mse_bc"),
        ("diffusion_bc_fp32", "mse_bc_fp32"),
        ("mse_bc_unfolded", "mse_bc"),
        ("diffusion_bc_unfolded", "diffusion_bc_cached"),
        ("diffusion_bc_torch_steps", "diffusion_bc_cached"),
        ("sampling_only_torch_steps", "sampling_only"),
        ("diffusion_bc_ddim5", "mse_bc"),
    ]
    ratios = {f"{a} / {b}": round(round_ratio(times, a, b), 3) for a, b in pairs}
    ratios["diffusion_bc_naive / diffusion_bc_cached"] = round(
        round_ratio(naive, "diffusion_bc_naive", "cached"), 2
    )
    result = {
        "ms_per_action": {k: round(v, 3) for k, v in ms.items()},
        "ratios": ratios,
        "config": {
            "input": [4, args.size, args.size],
            "T": args.steps,
            "batch": args.batch,
            "rounds": args.repeats,
            "inference_precision": f"{dbc.config.inference_precision} -> "
            + precision_name(dbc.config.inference_precision, device),
        },
        "hardware": hardware(device),
    }
    print(json.dumps(result, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
