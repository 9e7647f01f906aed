"""Pearce et al.'s token Transformer noise predictor (SPEC section 1, "denoiser").

Three 64-d tokens [time, noisy action, observation] pass through post-norm encoder blocks
with BatchNorm; the flattened output predicts the noise. The observation and time tokens do
not depend on the noisy action, so sampling computes them once and reuses them at every step.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from d2bc.policies.config import PolicyConfig

RESIDUAL_SCALE = 1.414  # the reference code's constant, kept exactly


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
        else:
            attn = self._fused_attention(x)
        h = self._norm(self.norm1, (attn + x) / RESIDUAL_SCALE)
        return self._norm(self.norm2, (self.ff(h) + h) / RESIDUAL_SCALE)

    def _fused_attention(self, x: torch.Tensor) -> torch.Tensor:
        """Inference path, equal to the reference layout up to float rounding.

        Linear(64 -> 3x1024) followed by the attention module's own Linear(1024 -> 1024) per
        q, k, v is one affine map 64 -> 1024 each; likewise out_proj then 1024 -> 64. Folding
        them reads 0.8 MB of weights per block instead of 17 MB: the denoising loop becomes
        cheap next to the encoder.
        """
        w_qkv, b_qkv, w_out, b_out = self._fused_weights()
        batch, tokens, _ = x.shape
        heads = self.attn.num_heads
        qkv = F.linear(x, w_qkv, b_qkv).view(batch, tokens, 3, heads, -1).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return F.linear(out.transpose(1, 2).reshape(batch, tokens, -1), w_out, b_out)

    @torch.no_grad()
    def _fused_weights(self) -> tuple[torch.Tensor, ...]:
        params = (
            self.to_qkv.weight,
            self.to_qkv.bias,
            self.attn.in_proj_weight,
            self.attn.in_proj_bias,
            self.attn.out_proj.weight,
            self.attn.out_proj.bias,
            self.attn_to_token.weight,
            self.attn_to_token.bias,
        )
        # Tensor versions change on every in-place update (optimiser step, load_state_dict).
        key = tuple((p.data_ptr(), p._version, p.dtype) for p in params)
        if getattr(self, "_fused_key", None) != key:
            w1, b1, w_in, b_in, w_o, b_o, w_t, b_t = params
            width = w_in.shape[0] // 3
            ws, bs = [], []
            for j in range(3):
                rows = slice(j * width, (j + 1) * width)
                ws.append(w_in[rows] @ w1[rows])
                bs.append(w_in[rows] @ b1[rows] + b_in[rows])
            self._fused = (torch.cat(ws), torch.cat(bs), w_t @ w_o, w_t @ b_o + b_t)
            self._fused_key = key
        return self._fused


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

    def predict_noise(
        self, noisy_action: torch.Tensor, time_token: torch.Tensor, obs_token: torch.Tensor
    ) -> torch.Tensor:
        """The per-step part of the network: everything that depends on the noisy action."""
        action_token = self.action_to_token(self.action_embed(noisy_action))
        action_token = action_token + self._position(2, noisy_action)
        x = torch.stack(torch.broadcast_tensors(time_token, action_token, obs_token), dim=1)
        for block in self.blocks:
            x = block(x)
        return self.head(x.flatten(1))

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
