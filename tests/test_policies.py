"""Architecture widths (SPEC section 1), losses (section 3), determinism and sampling paths."""

from __future__ import annotations

import pytest
import torch

from conftest import tiny_policy_config
from d2bc.policies import DiffusionConfig, PolicyConfig, build_policy


def linear_shapes(module: torch.nn.Module) -> list[tuple[int, int]]:
    """(in, out) of every Linear, in order."""
    return [
        (m.in_features, m.out_features) for m in module.modules() if isinstance(m, torch.nn.Linear)
    ]


@pytest.fixture(scope="module")
def paper_policies():
    return {
        k: build_policy(PolicyConfig(kind=k)) for k in ("mse_bc", "diffusion_bc", "diffusion_2bc")
    }


def test_encoder_flattens_192x192x4_to_4608(paper_policies):
    policy = paper_policies["mse_bc"]
    assert policy.config.feature_dim == 4608
    with torch.no_grad():
        features = policy.eval().encoder(torch.zeros(2, 4, 192, 192))
    assert features.shape == (2, 4608)
    convs = [m for m in policy.encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [tuple(c.weight.shape) for c in convs] == [
        (64, 4, 3, 3),
        (64, 64, 3, 3),
        (128, 64, 3, 3),
        (128, 128, 3, 3),
    ]
    assert all(c.stride == (1, 1) and c.padding == (1, 1) for c in convs)
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in policy.encoder.modules()) == 4


def test_mse_head_widths(paper_policies):
    assert linear_shapes(paper_policies["mse_bc"].head) == [
        (4608, 2304),
        (2304, 1024),
        (1024, 64),
        (64, 2),
    ]


def test_denoiser_widths(paper_policies):
    d = paper_policies["diffusion_bc"].denoiser
    assert linear_shapes(d.obs_embed) == [(4608, 128), (128, 128)]
    assert linear_shapes(d.action_embed) == [(2, 128), (128, 128)]
    assert d.time_embed.lin1.bias is None and tuple(d.time_embed.lin1.weight.shape) == (128, 1)
    assert tuple(d.time_embed.lin2.weight.shape) == (128, 128)
    for proj in (d.time_to_token, d.action_to_token, d.obs_to_token):
        assert (proj.in_features, proj.out_features) == (128, 64)
    assert tuple(d.pos_embed.lin1.weight.shape) == (64, 1)
    assert len(d.blocks) == 4
    for block in d.blocks:
        assert (block.to_qkv.in_features, block.to_qkv.out_features) == (64, 3 * 1024)
        assert block.attn.num_heads == 16 and block.attn.embed_dim == 1024
        assert tuple(block.attn.in_proj_weight.shape) == (3072, 1024)
        assert tuple(block.attn.out_proj.weight.shape) == (1024, 1024)
        assert (block.attn_to_token.in_features, block.attn_to_token.out_features) == (1024, 64)
        assert linear_shapes(block.ff) == [(64, 256), (256, 64)]
        assert isinstance(block.ff[1], torch.nn.GELU)
        assert block.norm1.num_features == block.norm2.num_features == 64
        assert block.attn.dropout == 0.0
    assert (d.head.in_features, d.head.out_features) == (192, 2)


def test_aux_head_widths_and_layers(paper_policies):
    aux = paper_policies["diffusion_2bc"].aux_head
    assert linear_shapes(aux) == [(4608, 2048), (2048, 512), (512, 128), (128, 32), (32, 2)]
    kinds = [type(m).__name__ for m in aux]
    assert kinds[:4] == ["Linear", "BatchNorm1d", "ReLU", "Dropout"]
    assert all(m.p == 0.3 for m in aux if isinstance(m, torch.nn.Dropout))
    assert "aux_head" not in " ".join(paper_policies["diffusion_2bc"].inference_state_dict())


def test_diffusion_2bc_shares_diffusion_bc_structure(paper_policies):
    d1 = {k: v.shape for k, v in paper_policies["diffusion_bc"].state_dict().items()}
    d2 = {k: v.shape for k, v in paper_policies["diffusion_2bc"].inference_state_dict().items()}
    assert d1 == d2


def _batch(config, n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 256, (n, *config.obs_shape), generator=g, dtype=torch.uint8)
    action = torch.rand(n, config.action_dim, generator=g) * 2 - 1
    return {"obs": obs, "action": action}


# Each generative policy and its 2BC variant, with the name of the generative loss term.
TWO_BC = pytest.mark.parametrize(
    ("base", "two_bc", "term"),
    [("diffusion_bc", "diffusion_2bc", "dbc"), ("flow_bc", "flow_2bc", "fm")],
)


@TWO_BC
def test_alpha_zero_is_exactly_the_generative_loss(base, two_bc, term):
    torch.manual_seed(0)
    d2 = build_policy(tiny_policy_config(two_bc))
    d1 = build_policy(tiny_policy_config(base))
    d1.load_state_dict(d2.inference_state_dict())
    batch = _batch(d1.config)
    torch.manual_seed(1)
    l1 = d1.loss(batch)["loss"]
    torch.manual_seed(1)
    terms = d2.loss(batch, alpha=0.0)
    assert torch.equal(terms["loss"], l1)
    assert torch.equal(terms[term], l1)


@TWO_BC
def test_alpha_one_trains_only_the_regression_path(base, two_bc, term):
    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config(two_bc))
    terms = policy.loss(_batch(policy.config), alpha=1.0)
    terms["loss"].backward()
    assert torch.equal(terms["loss"], terms["mse"])
    assert all(p.grad is None or not p.grad.any() for p in policy.denoiser.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.aux_head.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters())


@TWO_BC
def test_the_encoder_gradient_splits_exactly_by_alpha(base, two_bc, term):
    """The 2BC gradient split: at alpha = 0.3 the encoder's gradient is 0.3 times the
    regression term's plus 0.7 times the generative term's, each taken on its own."""
    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config(two_bc))
    batch = _batch(policy.config)

    def encoder_grad(weigh):
        policy.zero_grad()
        torch.manual_seed(1)  # the same timesteps and noise in every pass
        weigh(policy.loss(batch, alpha=0.3)).backward()
        return torch.cat([p.grad.flatten() for p in policy.encoder.parameters()])

    total = encoder_grad(lambda t: t["loss"])
    mse = encoder_grad(lambda t: t["mse"])
    generative = encoder_grad(lambda t: t[term])
    scale = float(total.abs().max())  # float rounding, relative to the gradient's size
    torch.testing.assert_close(total, 0.3 * mse + 0.7 * generative, atol=1e-5 * scale, rtol=1e-5)
    assert mse.abs().sum() > 0 and generative.abs().sum() > 0


@TWO_BC
def test_alpha_mixes_terms(base, two_bc, term):
    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config(two_bc))
    terms = policy.loss(_batch(policy.config), alpha=0.3)
    expected = 0.3 * terms["mse"] + 0.7 * terms[term]
    torch.testing.assert_close(terms["loss"], expected)


@pytest.mark.parametrize("kind", ["mse_bc", "diffusion_bc", "diffusion_2bc", "flow_bc", "flow_2bc"])
def test_same_seed_same_actions_and_bounds(kind):
    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config(kind))
    obs = _batch(policy.config, n=3)["obs"]
    a1 = policy.act(obs, 7, torch.Generator().manual_seed(5))
    a2 = policy.act(obs, 7, torch.Generator().manual_seed(5))
    assert a1.shape == (3, 7, 1)
    assert torch.equal(a1, a2)
    assert a1.min() >= -1 and a1.max() <= 1
    assert policy.training  # act restores the mode it found


def test_act_clips_to_environment_bounds():
    torch.manual_seed(0)
    config = tiny_policy_config("mse_bc")
    config.action_low, config.action_high = (0.0,), (0.5,)
    policy = build_policy(config)
    with torch.no_grad():
        policy.head[-1].bias.fill_(50.0)
    assert torch.all(policy.act(_batch(config, 2)["obs"]) == 0.5)


def test_encoder_runs_once_per_act_call():
    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config("diffusion_bc", num_steps=10, extra_steps=3))
    calls = []
    policy.encoder.register_forward_hook(lambda *_: calls.append(1))
    policy.act(_batch(policy.config, 2)["obs"], num_samples=300)
    assert len(calls) == 1


def test_fused_inference_attention_matches_reference_layout():
    torch.manual_seed(0)
    policy = build_policy(PolicyConfig(kind="diffusion_bc")).eval()
    block = policy.denoiser.blocks[0]
    x = torch.randn(5, 3, 64)
    reference = block(x)  # grad enabled -> reference layout
    with torch.no_grad():
        fused = block(x)
    torch.testing.assert_close(fused, reference, atol=1e-5, rtol=1e-4)
    with torch.no_grad():  # a weight update must invalidate the fused cache
        block.to_qkv.weight.mul_(2.0)
        fused2 = block(x)
    reference2 = block(x)
    torch.testing.assert_close(fused2, reference2, atol=1e-5, rtol=1e-4)


def test_inference_denoising_step_matches_the_reference_network_after_training():
    """`denoise_step` (fused attention, BatchNorm folded to scale and shift, cached position)
    equals the module layout in eval mode, also once BatchNorm has running statistics."""
    torch.manual_seed(0)
    policy = build_policy(PolicyConfig(kind="diffusion_bc"))
    denoiser = policy.denoiser
    features = torch.randn(6, policy.config.feature_dim)
    for _ in range(3):  # training-mode passes move the running statistics off their init
        denoiser(features, torch.randn(6, 2), torch.rand(6, 1))
    denoiser.eval()
    noisy, time_input = torch.randn(6, 2), torch.rand(6, 1)
    reference = denoiser(features, noisy, time_input)  # grad enabled -> module layout
    with torch.no_grad():
        fused = denoiser(features, noisy, time_input)
        bn = denoiser.blocks[0].norm1
        bn.running_mean.add_(0.5)  # a changed buffer must rebuild the folded tensors
        moved = denoiser(features, noisy, time_input)
    torch.testing.assert_close(fused, reference, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(moved, denoiser(features, noisy, time_input).detach(), atol=1e-5,
                               rtol=1e-4)  # fmt: skip
    assert not torch.allclose(moved, fused)


def test_encoder_with_batch_norm_folded_matches_the_layers_after_training():
    """Inference folds each BatchNorm into its convolution; the result equals the layers in
    eval mode, and follows a training step (new weights, new running statistics)."""
    from d2bc.policies.encoder import unfolded_batch_norm

    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config("mse_bc"))
    encoder = policy.encoder
    obs = policy.prepare_obs(_batch(policy.config, n=4)["obs"])
    optimiser = torch.optim.SGD(encoder.parameters(), lr=0.1)

    def folded_and_layers() -> tuple[torch.Tensor, torch.Tensor]:
        encoder.eval()
        with torch.no_grad():
            folded = encoder(obs)
            with unfolded_batch_norm():
                layers = encoder(obs)
        reference = encoder(obs).detach()  # grad enabled: the layers, whatever the switch
        torch.testing.assert_close(layers, reference)
        return folded, layers

    encoder.train()
    encoder(obs).square().mean().backward()  # running statistics move off their init
    optimiser.step()
    first, layers = folded_and_layers()
    torch.testing.assert_close(first, layers, atol=1e-5, rtol=1e-4)
    encoder.train()
    optimiser.zero_grad()
    encoder(obs).square().mean().backward()
    optimiser.step()
    second, layers = folded_and_layers()
    torch.testing.assert_close(second, layers, atol=1e-5, rtol=1e-4)
    assert not torch.allclose(second, first)  # the folded weights followed the update


def test_act_samples_in_eval_mode_whatever_mode_it_finds():
    """act is eval mode (BatchNorm's running statistics) from a training policy, an eval one,
    or an eval one with a submodule left training; it restores the policy's own mode."""
    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config("diffusion_bc"))
    batch = _batch(policy.config, n=4)
    policy.loss(batch, alpha=0.0)  # running statistics move off their init
    obs = batch["obs"][:2]

    def act() -> torch.Tensor:
        return policy.act(obs, 3, torch.Generator().manual_seed(1))

    expected = act()
    assert all(m.training for m in policy.modules())
    policy.eval()
    torch.testing.assert_close(act(), expected)
    assert not any(m.training for m in policy.modules())
    policy.denoiser.train()
    torch.testing.assert_close(act(), expected)


@pytest.mark.parametrize("batch", [1, 2, 7])  # its own loops at 1-2 samples, BLAS at 7
def test_compiled_cpu_step_matches_the_torch_step(batch):
    """The compiled step (re-associated attention) equals PyTorch's `denoise_step` up to float
    rounding, follows a weight update, and autocast keeps the PyTorch path."""
    from d2bc.policies.denoiser import denoise_step

    torch.manual_seed(0)
    policy = build_policy(PolicyConfig(kind="diffusion_bc"))
    denoiser = policy.denoiser
    for _ in range(2):  # move BatchNorm's running statistics off their init
        denoiser(torch.randn(8, policy.config.feature_dim), torch.randn(8, 2), torch.rand(8, 1))
    denoiser.eval()
    with torch.no_grad():
        features = torch.randn(batch, policy.config.feature_dim)
        obs = denoiser.observation_token(features)
        time = denoiser.time_token(torch.rand(1, 1))[0]
        position = denoiser.action_position(features)
        noisy = torch.randn(batch, 2)

        def torch_step():
            return denoise_step(noisy, time, obs, position, denoiser.inference_tensors(), 16)

        compiled_step = denoiser.predict_noise(noisy, time, obs, position)
        torch.testing.assert_close(compiled_step, torch_step(), atol=1e-6, rtol=1e-5)
        denoiser.head.weight.mul_(-1.0)  # an in-place update must rebuild the compiled maps
        denoiser.blocks[1].ff[0].bias.add_(0.3)
        torch.testing.assert_close(denoiser.predict_noise(noisy, time, obs, position),
                                   torch_step(), atol=1e-6, rtol=1e-5)  # fmt: skip
        with torch.autocast("cpu", dtype=torch.bfloat16):  # PyTorch's path: bf16 out
            assert denoiser.predict_noise(noisy, time, obs, position).dtype == torch.bfloat16


def test_compiled_erf_is_within_float_rounding_of_math_erf():
    """The compiled GELU's erf (Eigen's rational approximation) against libm's, in float64,
    over its whole range, the clamp at +-4 included, and odd."""
    import math

    import numpy as np

    from d2bc.policies.denoiser_cpu import erf

    xs = np.linspace(-6.0, 6.0, 4801, dtype=np.float32)
    ours = np.array([erf(x) for x in xs])
    assert np.abs(ours - np.array([math.erf(float(x)) for x in xs])).max() < 5e-7
    assert (ours == -ours[::-1]).all()


@pytest.mark.parametrize(
    ("options", "batch", "samples"),
    [
        ({}, 1, 1),
        ({"extra_steps": 4}, 2, 3),
        ({"sampler": "ddim", "ddim_steps": 5}, 1, 2),
        ({"context_dropout": 0.2, "guidance_weight": 1.5}, 3, 1),
    ],
)
def test_compiled_sampling_chain_matches_the_pytorch_loop(options, batch, samples):
    """The compiled reverse chain (one call for every step) gives the PyTorch loop's samples
    from the same generator, for each sampler, Diffusion-X and guidance, and the same bits
    again from the same seed."""
    from d2bc.policies.denoiser_cpu import torch_steps_only

    torch.manual_seed(0)
    policy = build_policy(PolicyConfig(kind="diffusion_bc", diffusion=DiffusionConfig(**options)))
    policy.eval()
    features = torch.randn(batch, policy.config.feature_dim)
    with torch.no_grad():
        compiled = policy.sample_from_features(features, samples, torch.Generator().manual_seed(3))
        with torch_steps_only():
            loop = policy.sample_from_features(features, samples, torch.Generator().manual_seed(3))
        again = policy.sample_from_features(features, samples, torch.Generator().manual_seed(3))
    assert compiled.shape == (batch, samples, 2)
    assert torch.equal(compiled, again)
    torch.testing.assert_close(compiled, loop, atol=2e-5, rtol=1e-5)
    assert not torch.allclose(compiled[:, :1], compiled[:, -1:]) or samples == 1


@pytest.mark.parametrize(
    "options",
    [
        {"sampler": "ddim", "ddim_steps": 5},
        {"extra_steps": 4},
        {"context_dropout": 0.2, "guidance_weight": 1.5},
        {"double_count_beta1": True, "negate_context": True},
    ],
)
def test_sampler_options_produce_bounded_finite_actions(options):
    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config("diffusion_2bc", **options))
    batch = _batch(policy.config)
    assert torch.isfinite(policy.loss(batch, 0.3)["loss"])
    actions = policy.act(batch["obs"][:2], 4, torch.Generator().manual_seed(0))
    assert actions.shape == (2, 4, 1) and torch.isfinite(actions).all()


def test_negate_context_flips_the_observation_embedding():
    torch.manual_seed(0)
    plain = build_policy(tiny_policy_config("diffusion_bc"))
    torch.manual_seed(0)
    quirk = build_policy(tiny_policy_config("diffusion_bc", negate_context=True))
    features = torch.randn(3, plain.config.feature_dim)
    pos = plain.denoiser._position(3, features)
    a = plain.denoiser.observation_token(features) - plain.denoiser.obs_to_token.bias - pos
    b = quirk.denoiser.observation_token(features) - quirk.denoiser.obs_to_token.bias - pos
    torch.testing.assert_close(a, -b)


def test_observation_shape_mismatch_is_a_clear_error():
    from d2bc.errors import D2BCError

    policy = build_policy(tiny_policy_config("mse_bc"))
    with pytest.raises(D2BCError, match="does not match"):
        policy.act(torch.zeros(1, 3, 16, 16, dtype=torch.uint8))


@pytest.mark.parametrize(
    ("solver", "steps", "batch", "samples"), [("euler", 4, 2, 3), ("midpoint", 2, 1, 2)]
)
def test_compiled_flow_sampling_matches_the_pytorch_loop(solver, steps, batch, samples):
    """Flow sampling on the compiled CPU step gives the PyTorch path's samples from the same
    generator (Euler: the whole chain in one compiled call; midpoint: a step per pass)."""
    from d2bc.policies.denoiser_cpu import torch_steps_only

    torch.manual_seed(0)
    config = PolicyConfig(kind="flow_bc")
    config.flow.solver, config.flow.steps = solver, steps
    policy = build_policy(config).eval()
    features = torch.randn(batch, policy.config.feature_dim)
    with torch.no_grad():
        compiled = policy.sample_from_features(features, samples, torch.Generator().manual_seed(3))
        with torch_steps_only():
            loop = policy.sample_from_features(features, samples, torch.Generator().manual_seed(3))
    assert compiled.shape == (batch, samples, 2)
    torch.testing.assert_close(compiled, loop, atol=2e-5, rtol=1e-5)


def test_euler_flow_sampling_matches_diffusers_flow_match_euler():
    """Oracle: diffusers' FlowMatchEulerDiscreteScheduler, given the same times (sigmas) and
    the same velocity network, takes the same Euler steps from the same initial noise."""
    from diffusers import FlowMatchEulerDiscreteScheduler

    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config("flow_bc")).eval()
    policy.config.flow.steps = 5
    features = torch.randn(3, policy.config.feature_dim)
    denoiser = policy.denoiser
    with torch.no_grad():
        ours = policy.sample_from_features(features, 2, torch.Generator().manual_seed(7))
        x = torch.randn((6, 1), generator=torch.Generator().manual_seed(7))
        obs_token = denoiser.observation_token(features).repeat_interleave(2, 0)
        scheduler = FlowMatchEulerDiscreteScheduler()
        scheduler.set_timesteps(sigmas=[1.0, 0.8, 0.6, 0.4, 0.2])
        for sigma, timestep in zip(scheduler.sigmas[:-1], scheduler.timesteps, strict=True):
            time_input = sigma.reshape(1, 1).float()
            v = denoiser.predict_noise(x, denoiser.time_token(time_input), obs_token)
            x = scheduler.step(v, timestep, x).prev_sample
    torch.testing.assert_close(ours.reshape(6, 1), x, atol=1e-5, rtol=1e-5)


def test_flow_policies_refuse_classifier_free_guidance():
    from d2bc.errors import D2BCError

    with pytest.raises(D2BCError, match=r"flow policies take no classifier-free guidance"):
        build_policy(tiny_policy_config("flow_bc", context_dropout=0.1))
