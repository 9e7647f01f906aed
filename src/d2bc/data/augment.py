"""Training-batch augmentation: random shift (pad and crop), as DrQ (Kostrikov et al. 2020)
and diffusion_policy's crop randomiser use for image observations.

Each sample of a batch is padded by `pad` pixels on every side, repeating its edge pixels,
and cropped back to its size at an offset drawn uniformly from [0, 2 pad] in each axis; all
frames of one sample's stack move together (the stack is one observation). The offsets come
from a generator the trainer seeds per epoch, so a run resumes to the same numbers. Applied
to training batches only, never at evaluation; off (`data.random_shift = 0`) in every preset.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(obs: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """`obs` (B, C, H, W), each sample shifted by up to `pad` pixels; same dtype and shape."""
    if pad <= 0:
        return obs
    n, _, h, w = obs.shape
    padded = F.pad(obs.float(), (pad, pad, pad, pad), mode="replicate").to(obs.dtype)
    dy = torch.randint(0, 2 * pad + 1, (n,), generator=generator).tolist()
    dx = torch.randint(0, 2 * pad + 1, (n,), generator=generator).tolist()
    return torch.stack(
        [padded[i, :, y : y + h, x : x + w] for i, (y, x) in enumerate(zip(dy, dx, strict=True))]
    )
