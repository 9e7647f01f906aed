"""The denoiser's per-step network in NumPy, what CPU sampling runs at every denoising step.

One step is about 40 operations on a (batch, 3 tokens, 64) array. On a CPU PyTorch spends
10-50 us dispatching each one, more than its arithmetic; NumPy spends about 1 us. The attention
is also re-associated, exactly in real arithmetic, so that a step reads half the weights:

- scores: (Wq_h x_i + bq_h) . (Wk_h x_j + bk_h) / sqrt(d) equals x_j . u_hi plus terms that do
  not depend on the key j (softmax drops them), with u_hi = A_h x_i + c_h,
  A_h = Wk_h^T Wq_h / sqrt(d) and c_h = Wk_h^T bq_h / sqrt(d): one 64 -> 16 x 64 map;
- values and output: W_o (concat_h (Wv_h y_hi + bv_h)) + b_o with y_hi = sum_j p_hij x_j
  is one 16 x 64 -> 64 map G = [W_o,h Wv_h]_h plus the bias W_o bv + b_o.

The combined maps are formed in float64 once per weight change. `denoiser.denoise_step`
(PyTorch) stays the reference and the path on GPUs and under autocast; the tests hold the two
together.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import torch
from threadpoolctl import ThreadpoolController

LEAKY_SLOPE = 0.01  # torch.nn.LeakyReLU's default, as the action embedding uses
_HALF = np.float32(0.5)
_INV_SQRT2 = np.float32(0.5**0.5)


def _f32(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().double().numpy().astype(np.float32))


class CpuDenoiseStep:
    """`denoise_step` for float32 CPU arrays, built from `TransformerDenoiser.inference_tensors`."""

    def __init__(self, tensors: tuple, heads: int) -> None:
        (w1, b1, w2, b2, w_token, b_token), blocks, (w_head, b_head) = tensors
        self.heads = heads
        # Action embedding and token projection, weights transposed for `x @ W`.
        self.embed = tuple(_f32(t) for t in (w1.T, b1, w2.T, b2, w_token.T, b_token))
        self.head = (_f32(w_head.T), _f32(b_head))
        self.blocks = [self._block(block) for block in blocks]

    def _block(self, tensors: tuple[torch.Tensor, ...]) -> tuple[np.ndarray, ...]:
        w_qkv, b_qkv, w_out, b_out, scale1, shift1, w_ff1, b_ff1, w_ff2, b_ff2, scale2, shift2 = (
            t.detach().cpu().double() for t in tensors
        )
        width = w_qkv.shape[0] // 3
        dim = width // self.heads
        wq, wk, wv = w_qkv.split(width)
        bq, _, bv = b_qkv.split(width)
        heads = [slice(h * dim, (h + 1) * dim) for h in range(self.heads)]
        root = dim**0.5
        scores = torch.cat([wq[h].T @ wk[h] for h in heads], dim=1) / root  # (in, heads x in)
        scores_bias = torch.cat([bq[h] @ wk[h] for h in heads]) / root
        values = torch.cat([w_out[:, h] @ wv[h] for h in heads], dim=1).T  # (heads x in, out)
        values_bias = w_out @ bv + b_out
        return tuple(_f32(t) for t in (scores, scores_bias, values, values_bias, scale1, shift1,
                                       w_ff1.T, b_ff1, w_ff2.T, b_ff2, scale2, shift2))  # fmt: skip

    def __call__(
        self,
        noisy_action: np.ndarray,
        time_token: np.ndarray,
        obs_token: np.ndarray,
        action_position: np.ndarray,
    ) -> np.ndarray:
        """Predicted noise (batch, action_dim) from arrays shaped as `denoise_step`'s tensors."""
        w1, b1, w2, b2, w_token, b_token = self.embed
        batch = noisy_action.shape[0]
        e = noisy_action @ w1 + b1
        e = np.where(e > 0, e, e * np.float32(LEAKY_SLOPE))
        action_token = (e @ w2 + b2) @ w_token + b_token + action_position
        dim = action_token.shape[-1]
        x = np.empty((batch, 3, dim), np.float32)
        x[:, 0], x[:, 1], x[:, 2] = time_token, action_token, obs_token
        for block in self.blocks:
            x = self._block_step(x, block)
        w_head, b_head = self.head
        return x.reshape(batch, -1) @ w_head + b_head

    def _block_step(self, x: np.ndarray, block: tuple[np.ndarray, ...]) -> np.ndarray:
        scores, scores_bias, values, values_bias, scale1, shift1, w_ff1, b_ff1, w_ff2, b_ff2, \
            scale2, shift2 = block  # fmt: skip
        batch, tokens, dim = x.shape
        u = x.reshape(batch * tokens, dim) @ scores + scores_bias
        # Scores with the key first, (b, j, i x h): softmax over axis 1 runs on contiguous rows.
        p = x @ u.reshape(batch, tokens * self.heads, dim).transpose(0, 2, 1)
        p -= p.max(axis=1, keepdims=True)
        np.exp(p, out=p)
        p /= p.sum(axis=1, keepdims=True)
        y = (p.transpose(0, 2, 1) @ x).reshape(batch * tokens, self.heads * dim)
        attn = (y @ values + values_bias).reshape(batch, tokens, dim)
        h = (attn + x) * scale1 + shift1
        f = h @ w_ff1 + b_ff1
        erf = f * _INV_SQRT2
        torch.from_numpy(erf).erf_()  # in place; PyTorch's vectorised erf (scipy's is 2-4x slower)
        f *= _HALF + _HALF * erf  # exact GELU, as torch.nn.GELU()
        return ((f @ w_ff2 + b_ff2) + h) * scale2 + shift2


_enabled = True
_blas: ThreadpoolController | None = None


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """NumPy's BLAS on one thread: these matrices are tiny, and OpenBLAS's spinning threads
    beside PyTorch's on a 2-core machine made a 10-vehicle sampling call 30x slower."""
    global _blas
    if _blas is None:
        _blas = ThreadpoolController()
    with _blas.limit(limits=1, user_api="blas"):
        yield


@contextlib.contextmanager
def torch_steps_only() -> Iterator[None]:
    """Sample with PyTorch's `denoise_step` on the CPU too (benchmarks, comparisons)."""
    global _enabled
    before, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = before


def runs_on_cpu_kernel(*tensors: torch.Tensor) -> bool:
    """Whether a step's inputs can take the NumPy path: float32 CPU tensors outside autocast."""
    return (
        _enabled
        and not torch.is_autocast_enabled("cpu")
        and all(
            t.device.type == "cpu" and t.dtype == torch.float32 and not t.requires_grad
            for t in tensors
        )
    )
