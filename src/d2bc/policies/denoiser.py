"""Pearce et al.'s token Transformer noise predictor (SPEC section 1, "denoiser").

Three 64-d tokens [time, noisy action, observation] pass through post-norm encoder blocks
with BatchNorm; the flattened output predicts the noise. The observation and time tokens do
not depend on the noisy action, so sampling computes them once and reuses them at every step.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from d2bc.policies.config import PolicyConfig
from d2bc.policies.denoiser_cpu import CpuDenoiseStep, runs_on_cpu_kernel, single_threaded_blas
from d2bc.policies.schedule import NoiseSchedule

RESIDUAL_SCALE = 1.414  # the reference code's constant, kept exactly
# (noisy_action, time_token, obs_token, action_position) -> predicted noise
NoisePredictor = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class TimeSiren(nn.Module):
    """e(t) = W2 sin(W1 t) + b2, with W1 bias-free."""

    def __init__(self, in_dim: int, emb_dim: int) -> None:
        super().__init__()
        self.lin1 = nn.Linear(in_dim, emb_dim, bias=False)
        self.lin2 = nn.Linear(emb_dim, emb_dim)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.lin2(torch.sin(self.lin1(t)))


class TransformerBlock(nn.Module):
    """Linear 64 -> q, k, v (1024 each); multi-head attention with its own in/out projections;
    1024 -> 64; residual / 1.414; BatchNorm; feed-forward 64 -> 256 -> 64 (GELU); residual / 1.414;
    BatchNorm. BatchNorm statistics are taken over batch x tokens.
    """

    def __init__(self, token_dim: int, num_heads: int, ff_dim: int) -> None:
        super().__init__()
        width = token_dim * num_heads
        self.to_qkv = nn.Linear(token_dim, 3 * width)
        self.attn = nn.MultiheadAttention(width, num_heads, batch_first=True)
        self.attn_to_token = nn.Linear(width, token_dim)
        self.norm1 = nn.BatchNorm1d(token_dim)
        self.ff = nn.Sequential(
            nn.Linear(token_dim, ff_dim), nn.GELU(), nn.Linear(ff_dim, token_dim)
        )
        self.norm2 = nn.BatchNorm1d(token_dim)

    @staticmethod
    def _norm(norm: nn.BatchNorm1d, x: torch.Tensor) -> torch.Tensor:
        return norm(x.transpose(1, 2)).transpose(1, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, tokens, token_dim)
        if self.training or torch.is_grad_enabled():
            q, k, v = self.to_qkv(x).chunk(3, dim=-1)
            attn, _ = self.attn(q, k, v, need_weights=False)
            attn = self.attn_to_token(attn)
            h = self._norm(self.norm1, (attn + x) / RESIDUAL_SCALE)
            return self._norm(self.norm2, (self.ff(h) + h) / RESIDUAL_SCALE)
        return block_step(x, self.inference_tensors(), self.attn.num_heads)

    @torch.no_grad()
    def inference_tensors(self) -> tuple[torch.Tensor, ...]:
        """The block as plain tensors for `block_step`, rebuilt when a weight changes.

        Linear(64 -> 3x1024) followed by the attention module's own Linear(1024 -> 1024) per
        q, k, v is one affine map 64 -> 1024 each; likewise out_proj then 1024 -> 64: 0.8 MB
        of weights per block instead of 17 MB. BatchNorm with running statistics after the
        1 / 1.414 is one affine map per channel, y * scale + shift.
        """
        params = [self.to_qkv.weight, self.to_qkv.bias, self.attn.in_proj_weight,
                  self.attn.in_proj_bias, self.attn.out_proj.weight, self.attn.out_proj.bias,
                  self.attn_to_token.weight, self.attn_to_token.bias,
                  *self.ff.parameters(), *self.norm1.parameters(), *self.norm1.buffers(),
                  *self.norm2.parameters(), *self.norm2.buffers()]  # fmt: skip
        # Tensor versions change on every in-place update (optimiser step, load_state_dict).
        key = tuple((p.data_ptr(), p._version, p.dtype) for p in params)
        if getattr(self, "_inference_key", None) != key:
            w1, b1, w_in, b_in, w_o, b_o, w_t, b_t = params[:8]
            width = w_in.shape[0] // 3
            ws, bs = [], []
            for j in range(3):
                rows = slice(j * width, (j + 1) * width)
                ws.append(w_in[rows] @ w1[rows])
                bs.append(w_in[rows] @ b1[rows] + b_in[rows])
            norms = []
            for norm in (self.norm1, self.norm2):
                assert norm.running_mean is not None and norm.running_var is not None
                inv = norm.weight / torch.sqrt(norm.running_var + norm.eps)
                norms.append((inv / RESIDUAL_SCALE, norm.bias - norm.running_mean * inv))
            ff1, ff2 = self.ff[0], self.ff[2]
            self._inference = (torch.cat(ws), torch.cat(bs), w_t @ w_o, w_t @ b_o + b_t,
                               *norms[0], ff1.weight, ff1.bias, ff2.weight, ff2.bias,
                               *norms[1])  # fmt: skip
            self._inference_key = key
        return self._inference


def block_step(x: torch.Tensor, tensors: tuple[torch.Tensor, ...], heads: int) -> torch.Tensor:
    """A `TransformerBlock` in eval mode from its `inference_tensors`, equal to the reference
    layout up to float rounding: 9 operations instead of about 20."""
    w_qkv, b_qkv, w_out, b_out, scale1, shift1, w_ff1, b_ff1, w_ff2, b_ff2, scale2, shift2 = tensors
    batch, tokens, _ = x.shape
    qkv = F.linear(x, w_qkv, b_qkv).view(batch, tokens, 3, heads, -1).permute(2, 0, 3, 1, 4)
    attn = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
    attn = F.linear(attn.transpose(1, 2).reshape(batch, tokens, -1), w_out, b_out)
    h = torch.addcmul(shift1, attn + x, scale1)
    ff = F.linear(F.gelu(F.linear(h, w_ff1, b_ff1)), w_ff2, b_ff2)
    return torch.addcmul(shift2, ff + h, scale2)


class TransformerDenoiser(nn.Module):
    """eps_theta(f(o), a_t, t) for Diffusion-BC and Diffusion-2BC."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        e, d = config.embed_dim, config.token_dim
        self.negate_context = config.diffusion.negate_context
        self.obs_embed = nn.Sequential(
            nn.Linear(config.feature_dim, e), nn.LeakyReLU(), nn.Linear(e, e)
        )
        self.action_embed = nn.Sequential(
            nn.Linear(config.action_dim, e), nn.LeakyReLU(), nn.Linear(e, e)
        )
        self.time_embed = TimeSiren(1, e)
        self.time_to_token = nn.Linear(e, d)
        self.action_to_token = nn.Linear(e, d)
        self.obs_to_token = nn.Linear(e, d)
        self.pos_embed = TimeSiren(1, d)
        self.blocks = nn.ModuleList(
            TransformerBlock(d, config.num_heads, config.ff_dim) for _ in range(config.num_blocks)
        )
        self.head = nn.Linear(3 * d, config.action_dim)

    def _position(self, k: int, like: torch.Tensor) -> torch.Tensor:
        return self.pos_embed(like.new_full((1, 1), float(k)))

    def observation_token(
        self, features: torch.Tensor, drop_context: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Token of the observation features; rows with drop_context=True get a zero embedding."""
        emb = self.obs_embed(features)
        if drop_context is not None:
            emb = emb * (~drop_context).to(emb.dtype)[:, None]
        if self.negate_context:
            emb = -emb
        return self.obs_to_token(emb) + self._position(3, emb)

    def time_token(self, time_input: torch.Tensor) -> torch.Tensor:
        """Token of the normalised time t/T, shape (N, 1) -> (N, token_dim)."""
        return self.time_to_token(self.time_embed(time_input)) + self._position(1, time_input)

    def action_position(self, like: torch.Tensor) -> torch.Tensor:
        """The action token's position embedding (a constant: samplers compute it once)."""
        return self._position(2, like)

    def predict_noise(
        self,
        noisy_action: torch.Tensor,
        time_token: torch.Tensor,
        obs_token: torch.Tensor,
        action_position: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The per-step part of the network: everything that depends on the noisy action."""
        if action_position is None:
            action_position = self.action_position(noisy_action)
        if not (self.training or torch.is_grad_enabled()):
            return self._eval_step(obs_token)(noisy_action, time_token, obs_token, action_position)
        action_token = self.action_to_token(self.action_embed(noisy_action)) + action_position
        x = torch.stack(torch.broadcast_tensors(time_token, action_token, obs_token), dim=1)
        for block in self.blocks:
            x = block(x)
        return self.head(x.flatten(1))

    @torch.no_grad()
    def inference_tensors(self) -> tuple:
        """The per-step network as plain tensors for `denoise_step` (each block's cached)."""
        first, second = self.action_embed[0], self.action_embed[2]
        embed = (first.weight, first.bias, second.weight, second.bias,
                 self.action_to_token.weight, self.action_to_token.bias)  # fmt: skip
        blocks = tuple(block.inference_tensors() for block in self.blocks)  # type: ignore[operator]
        return embed, blocks, (self.head.weight, self.head.bias)

    def _eval_step(self, obs_token: torch.Tensor) -> NoisePredictor:
        """The eval-mode step, its weights looked up once: the compiled one for float32 CPU
        tensors outside autocast (BLAS held to one thread), else PyTorch's `denoise_step`."""
        if runs_on_cpu_kernel(obs_token):
            cpu_step = self.cpu_step()

            def compiled(*inputs: torch.Tensor) -> torch.Tensor:
                with single_threaded_blas():
                    return torch.from_numpy(cpu_step(*(t.numpy() for t in inputs)))

            return compiled
        tensors, heads = self.inference_tensors(), self.blocks[0].attn.num_heads
        return lambda *inputs: denoise_step(*inputs, tensors, heads)

    def reverse_process(
        self,
        sample: torch.Tensor,
        noise: torch.Tensor,
        time_input: torch.Tensor,
        obs_token: torch.Tensor,
        coefficients: torch.Tensor,
        guidance_weight: float = 0.0,
    ) -> torch.Tensor:
        """The whole reverse chain from `sample` = a_T: step j predicts eps at time_input[j]
        and applies `NoiseSchedule.reverse_step` with coefficients[j] and noise[j].

        With guidance_weight w > 0, obs_token holds the conditional rows, then the
        unconditional ones, and eps = (1 + w) eps_cond - w eps_uncond. In eval mode without
        gradients, float32 CPU tensors outside autocast take one compiled call for the whole
        chain (`CpuDenoiseStep.reverse`), with the time tokens kept per weights and times;
        anything else takes this PyTorch loop."""
        inputs = (sample, noise, time_input, obs_token, coefficients)
        inference = not (self.training or torch.is_grad_enabled())
        if inference and runs_on_cpu_kernel(*inputs):
            cpu_step = self.cpu_step()
            times = time_input.numpy().tobytes()
            if times not in cpu_step.tokens:
                position = self.action_position(time_input)
                cpu_step.tokens[times] = (self.time_token(time_input).numpy(), position.numpy())
            time_tokens, position = cpu_step.tokens[times]
            arrays = (sample.numpy(), noise.numpy(), time_tokens, obs_token.numpy(), position)
            with single_threaded_blas():
                return torch.from_numpy(
                    cpu_step.reverse(*arrays, coefficients.numpy(), guidance_weight)
                )
        predict = self._eval_step(obs_token) if inference else self.predict_noise
        time_tokens, position = self.time_token(time_input), self.action_position(time_input)
        for j in range(coefficients.shape[0]):
            if guidance_weight > 0:
                both = torch.cat([sample, sample])
                eps_c, eps_u = predict(both, time_tokens[j], obs_token, position).chunk(2)
                eps = (1 + guidance_weight) * eps_c - guidance_weight * eps_u
            else:
                eps = predict(sample, time_tokens[j], obs_token, position)
            sample = NoiseSchedule.reverse_step(sample, eps, coefficients[j], noise[j])
        return sample

    @torch.no_grad()
    def cpu_step(self) -> CpuDenoiseStep:
        """The compiled CPU step for the current weights, rebuilt when one changes.

        The key is every parameter's and buffer's identity, storage and version (which each
        in-place update bumps: optimiser steps, load_state_dict): one pass over the modules,
        about 90 us here, where asking each block for its tensors took 200 us per action."""
        tensors = [t for m in self.modules() for group in (m._parameters, m._buffers)
                   for t in group.values() if t is not None]  # fmt: skip
        key = [(id(t), t.data_ptr(), t._version) for t in tensors]
        if getattr(self, "_cpu_key", None) != key:
            self._cpu_step = CpuDenoiseStep(self.inference_tensors(), self.blocks[0].attn.num_heads)
            self._cpu_key, self._cpu_tensors = key, tensors  # held: ids and storages stay unique
        return self._cpu_step

    def forward(
        self,
        features: torch.Tensor,
        noisy_action: torch.Tensor,
        time_input: torch.Tensor,
        drop_context: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return self.predict_noise(
            noisy_action,
            self.time_token(time_input),
            self.observation_token(features, drop_context),
        )


def denoise_step(
    noisy_action: torch.Tensor,
    time_token: torch.Tensor,
    obs_token: torch.Tensor,
    action_position: torch.Tensor,
    tensors: tuple,
    heads: int,
) -> torch.Tensor:
    """`TransformerDenoiser.predict_noise` in eval mode as a pure function of tensors (what
    a sampler calls once per step; nothing in it depends on Python state)."""
    (w1, b1, w2, b2, w_token, b_token), blocks, (w_head, b_head) = tensors
    embedded = F.linear(F.leaky_relu(F.linear(noisy_action, w1, b1)), w2, b2)
    action_token = F.linear(embedded, w_token, b_token) + action_position
    x = torch.stack(torch.broadcast_tensors(time_token, action_token, obs_token), dim=1)
    for block in blocks:
        x = block_step(x, block, heads)
    return F.linear(x.flatten(1), w_head, b_head)
