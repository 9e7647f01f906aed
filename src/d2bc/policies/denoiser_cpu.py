"""The denoiser's sampling chain as compiled CPU code (numba): every denoising step of a
sampling call, and each step's update, in one call.

One step is about 40 operations on a (batch, 3 tokens, 64) array. On a CPU PyTorch spends
10-50 us dispatching each one and NumPy about 1 us, more than the arithmetic of most of them;
compiled, a 20-step chain is one call. The attention is also re-associated, exactly in real
arithmetic, so that a step reads half the weights:

- scores: (Wq_h x_i + bq_h) . (Wk_h x_j + bk_h) / sqrt(d) equals x_j . u_hi plus terms that do
  not depend on the key j (softmax drops them), with u_hi = A_h x_i + c_h,
  A_h = Wk_h^T Wq_h / sqrt(d) and c_h = Wk_h^T bq_h / sqrt(d): one 64 -> 16 x 64 map;
- values and output: W_o (concat_h (Wv_h y_hi + bv_h)) + b_o with y_hi = sum_j p_hij x_j
  is one 16 x 64 -> 64 map G = [W_o,h Wv_h]_h plus the bias W_o bv + b_o.

The combined maps are formed in float64 once per weight change. `denoiser.denoise_step` and
`TransformerDenoiser.reverse_process`'s loop (PyTorch) stay the reference and the path on GPUs
and under autocast; the tests hold the two together. The code is single-threaded and its sums
are vectorised (fastmath reassociation only): on one machine it gives the same bits every
time; on another CPU the rounding may differ in the last place, as BLAS's does. The first call
after an install compiles for about 8 s; numba caches the result on disk (0.4 s to load).
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch


def numba_cache_dir(
    module_dir: Path, user_cache: Path, writable: Callable[[Path], bool]
) -> Path | None:
    """Where numba must cache the compiled chain, None where its own choice works: beside this
    module (`__pycache__`), else the user's cache (~/.cache/numba). A read-only install run by
    a user without a writable home has neither, and numba then refuses to compile ("cannot
    cache function: no locator available"): a folder of this user's in the temporary
    directory instead. A NUMBA_CACHE_DIR that is set is kept where this user can write there
    (or create it), and replaced by that folder where not (numba would refuse as above)."""
    configured = os.environ.get("NUMBA_CACHE_DIR")
    candidates = [Path(configured)] if configured else [module_dir / "__pycache__",
                                                        user_cache / "numba"]  # fmt: skip
    for folder in candidates:
        try:
            while not folder.exists() and folder.parent != folder:  # numba creates the rest
                folder = folder.parent
        except OSError:  # a parent this user may not even look into
            continue
        if writable(folder):
            return None
    return Path(tempfile.gettempdir()) / f"d2bc-numba-{os.getuid() if hasattr(os, 'getuid') else 0}"


def _writable(folder: Path) -> bool:
    return folder.is_dir() and os.access(folder, os.W_OK | os.X_OK)


def _user_cache() -> Path:
    try:
        return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    except RuntimeError:  # no home directory known for this user
        return Path("/nonexistent")


_folder = numba_cache_dir(Path(__file__).parent, _user_cache(), _writable)
if _folder is not None:
    os.environ["NUMBA_CACHE_DIR"] = str(_folder)  # numba reads it when first imported ...
    import numba

    numba.config.CACHE_DIR = str(_folder)  # ... and this, where it was imported already

from numba import njit  # noqa: E402  (after the cache folder is chosen)
from threadpoolctl import ThreadpoolController  # noqa: E402

LEAKY_SLOPE = 0.01  # torch.nn.LeakyReLU's default, as the action embedding uses
_INV_SQRT2 = np.float32(0.5**0.5)
# Rows (3 per sample) up to which `_affine` runs its own loops: 1-2 samples, measured at 1-32.
_FEW_ROWS = 6
# Reassociation and contraction (FMA) let the sums vectorise; no flag that changes the result
# for NaN, infinities or signed zeros (numba's fastmath=True would add those).
_FASTMATH = {"reassoc", "contract"}
_kernel = njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy")


@njit(cache=True, nogil=True, fastmath=_FASTMATH, error_model="numpy", inline="always")
def erf(x):  # pragma: no cover - compiled
    """erf of a float32 as Eigen evaluates it (`generic_fast_erf_float`, also XLA's f32 erf):
    an odd over an even polynomial on x clamped to [-4, 4], where erf is +-1 in float32.

    Branch-free, so the GELU loop vectorises: a step took 9% less time at batch 1 and 15% less
    at batch 10 than with libm's erff, a call per element. Within 5e-7 of math.erf (a test);
    PyTorch's own vectorised erf is within 6e-8."""
    x = min(max(x, np.float32(-4.0)), np.float32(4.0))
    x2 = x * x
    p = np.float32(-2.72614225801306e-10) * x2 + np.float32(2.77068142495902e-08)
    p = p * x2 + np.float32(-2.10102402082508e-06)
    p = p * x2 + np.float32(-5.69250639462346e-05)
    p = p * x2 + np.float32(-7.34990630326855e-04)
    p = p * x2 + np.float32(-2.95459980854025e-03)
    p = p * x2 + np.float32(-1.60960333262415e-02)
    q = np.float32(-1.45660718464996e-05) * x2 + np.float32(-2.13374055278905e-04)
    q = q * x2 + np.float32(-1.68282697438203e-03)
    q = q * x2 + np.float32(-7.37332916720468e-03)
    q = q * x2 + np.float32(-1.42647390514189e-02)
    return x * p / q


@_kernel
def _affine(x, w, b, out):  # pragma: no cover - compiled
    """out = x @ w.T + b, with w as torch.nn.Linear stores it, (out, in).

    Up to `_FEW_ROWS` rows this loop, three rows' dot products at a time; more rows go to
    BLAS (numba calls SciPy's). Measured at 1 to 32 samples: the loop is faster at 1-2, where
    BLAS's packing and dispatch outweigh 3-6 rows of arithmetic, BLAS from 3 on."""
    rows, inner = x.shape
    if rows > _FEW_ROWS:
        np.dot(x, w.T, out)
        out += b
        return
    whole = rows - rows % 3
    for r in range(0, whole, 3):
        x0, x1, x2 = x[r], x[r + 1], x[r + 2]
        for o in range(w.shape[0]):
            s0 = s1 = s2 = b[o]
            for k in range(inner):
                wk = w[o, k]
                s0 += wk * x0[k]
                s1 += wk * x1[k]
                s2 += wk * x2[k]
            out[r, o], out[r + 1, o], out[r + 2, o] = s0, s1, s2
    for r in range(whole, rows):
        for o in range(w.shape[0]):
            s = b[o]
            for k in range(inner):
                s += w[o, k] * x[r, k]
            out[r, o] = s


@_kernel
def _step(noisy, time_token, obs_token, position, embed, blocks, head, heads):  # pragma: no cover
    """Predicted noise (batch, action_dim); the token inputs have 1 or batch rows."""
    w1, b1, w2, b2, w_token, b_token = embed
    scores, scores_bias, values, values_bias, scale1, shift1, w_ff1, b_ff1, w_ff2, b_ff2, \
        scale2, shift2 = blocks  # fmt: skip
    w_head, b_head = head
    batch, dim = noisy.shape[0], w_token.shape[0]
    width = scores.shape[1]
    head_dim = width // heads
    rows = 3 * batch

    e1 = np.empty((batch, w1.shape[0]), np.float32)
    _affine(noisy, w1, b1, e1)
    for r in range(batch):
        for c in range(e1.shape[1]):
            if e1[r, c] < 0:
                e1[r, c] *= np.float32(LEAKY_SLOPE)
    e2 = np.empty((batch, w2.shape[0]), np.float32)
    _affine(e1, w2, b2, e2)
    action_token = np.empty((batch, dim), np.float32)
    _affine(e2, w_token, b_token, action_token)

    x = np.empty((rows, dim), np.float32)  # row 3 b + token, tokens [time, action, observation]
    for r in range(batch):
        t_row = r if time_token.shape[0] > 1 else 0
        o_row = r if obs_token.shape[0] > 1 else 0
        p_row = r if position.shape[0] > 1 else 0
        for c in range(dim):
            x[3 * r, c] = time_token[t_row, c]
            x[3 * r + 1, c] = action_token[r, c] + position[p_row, c]
            x[3 * r + 2, c] = obs_token[o_row, c]

    u = np.empty((rows, width), np.float32)
    y = np.empty((rows, width), np.float32)
    attn = np.empty((rows, dim), np.float32)
    ff = np.empty((rows, w_ff1.shape[1]), np.float32)
    out = np.empty((rows, dim), np.float32)
    p = np.empty((3, heads), np.float32)
    for block in range(scores.shape[0]):
        _affine(x, scores[block], scores_bias[block], u)
        for r in range(batch):
            for i in range(3):  # query token i: softmax over the keys j of x_j . u_hi
                q = 3 * r + i
                for h in range(heads):
                    for j in range(3):
                        s = np.float32(0.0)
                        for c in range(head_dim):
                            s += x[3 * r + j, c] * u[q, h * head_dim + c]
                        p[j, h] = s
                    top = max(p[0, h], p[1, h], p[2, h])
                    total = np.float32(0.0)
                    for j in range(3):
                        p[j, h] = math.exp(p[j, h] - top)
                        total += p[j, h]
                    for j in range(3):
                        p[j, h] /= total
                for h in range(heads):
                    p0, p1, p2 = p[0, h], p[1, h], p[2, h]
                    for c in range(head_dim):
                        y[q, h * head_dim + c] = (
                            p0 * x[3 * r, c] + p1 * x[3 * r + 1, c] + p2 * x[3 * r + 2, c]
                        )
        _affine(y, values[block], values_bias[block], attn)
        for q in range(rows):
            for c in range(dim):
                attn[q, c] = (attn[q, c] + x[q, c]) * scale1[block, c] + shift1[block, c]
        _affine(attn, w_ff1[block], b_ff1[block], ff)
        for q in range(rows):
            for c in range(ff.shape[1]):  # exact GELU, as torch.nn.GELU()
                f = ff[q, c]
                ff[q, c] = f * (np.float32(0.5) + np.float32(0.5) * erf(f * _INV_SQRT2))
        _affine(ff, w_ff2[block], b_ff2[block], out)
        for q in range(rows):
            for c in range(dim):
                x[q, c] = (out[q, c] + attn[q, c]) * scale2[block, c] + shift2[block, c]

    noise = np.empty((batch, w_head.shape[0]), np.float32)
    _affine(x.reshape(batch, 3 * dim), w_head, b_head, noise)
    return noise


@_kernel
def _reverse(  # pragma: no cover - compiled
    sample, noise, time_tokens, obs_token, position, coefficients, guidance, embed, blocks, head,
    heads,
):  # fmt: skip
    """`TransformerDenoiser.reverse_process`'s PyTorch loop, every step in this one call."""
    x = sample.copy()
    batch = x.shape[0]
    weight = np.float32(guidance)
    both = np.empty((2 * batch, x.shape[1]), np.float32)
    for j in range(coefficients.shape[0]):
        time_token = time_tokens[j : j + 1]
        if weight > 0:
            both[:batch] = x
            both[batch:] = x
            eps2 = _step(both, time_token, obs_token, position, embed, blocks, head, heads)
            eps = (np.float32(1.0) + weight) * eps2[:batch] - weight * eps2[batch:]
        else:
            eps = _step(x, time_token, obs_token, position, embed, blocks, head, heads)
        a, b, c, d = coefficients[j, 0], coefficients[j, 1], coefficients[j, 2], coefficients[j, 3]
        x = a * (x - b * eps) + c * eps + d * noise[j]
    return x


def _f32(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().double().numpy().astype(np.float32))


class CpuDenoiseStep:
    """`denoise_step` (a call) and the reverse chain (`reverse`) for float32 CPU arrays, built
    from `TransformerDenoiser.inference_tensors`."""

    def __init__(self, tensors: tuple, heads: int) -> None:
        embed, blocks, head = tensors
        self.heads = heads
        self.embed = tuple(_f32(t) for t in embed)
        self.head = tuple(_f32(t) for t in head)
        # What `TransformerDenoiser.reverse_process` keeps per these weights: time tokens and
        # the action position per set of time inputs (bytes of the float32 array).
        self.tokens: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        per_block = [self._block(block) for block in blocks]
        # One (blocks, ...) array per weight: the kernel takes 12 arrays, not 12 per block.
        self.blocks = tuple(np.ascontiguousarray(np.stack(w)) for w in zip(*per_block, strict=True))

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
        scores = torch.cat([wk[h].T @ wq[h] for h in heads]) / root  # (heads x in, in)
        scores_bias = torch.cat([wk[h].T @ bq[h] for h in heads]) / root
        values = torch.cat([w_out[:, h] @ wv[h] for h in heads], dim=1)  # (out, heads x in)
        values_bias = w_out @ bv + b_out
        return tuple(_f32(t) for t in (scores, scores_bias, values, values_bias, scale1, shift1,
                                       w_ff1, b_ff1, w_ff2, b_ff2, scale2, shift2))  # fmt: skip

    def __call__(
        self,
        noisy_action: np.ndarray,
        time_token: np.ndarray,
        obs_token: np.ndarray,
        action_position: np.ndarray,
    ) -> np.ndarray:
        """Predicted noise (batch, action_dim) from arrays shaped as `denoise_step`'s tensors."""
        dim = obs_token.shape[-1]
        tokens = (t.reshape(-1, dim) for t in (time_token, obs_token, action_position))
        return _step(noisy_action, *tokens, self.embed, self.blocks, self.head, self.heads)

    def reverse(
        self,
        sample: np.ndarray,
        noise: np.ndarray,
        time_tokens: np.ndarray,
        obs_token: np.ndarray,
        action_position: np.ndarray,
        coefficients: np.ndarray,
        guidance_weight: float,
    ) -> np.ndarray:
        """`TransformerDenoiser.reverse_process` on arrays: the whole chain in one call."""
        position = action_position.reshape(-1, obs_token.shape[-1])
        return _reverse(sample, noise, time_tokens, obs_token, position, coefficients,
                        float(guidance_weight), self.embed, self.blocks, self.head,
                        self.heads)  # fmt: skip


_enabled = True
_blas: ThreadpoolController | None = None


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """BLAS on one thread: these matrices are tiny, and OpenBLAS's spinning threads beside
    PyTorch's on a 2-core machine made a 10-vehicle sampling call 30x slower."""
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
    """Whether a step's inputs can take the compiled path: float32 CPU tensors outside autocast."""
    return (
        _enabled
        and not torch.is_autocast_enabled("cpu")
        and all(
            t.device.type == "cpu" and t.dtype == torch.float32 and not t.requires_grad
            for t in tensors
        )
    )
