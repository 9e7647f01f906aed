"""Training on several processes with PyTorch's DistributedDataParallel (gloo on CPU, NCCL on GPU).

    torchrun --nproc-per-node N -m d2bc train STORE --preset ... --out RUN
    d2bc train STORE --preset ... --out RUN --nproc N        (the same, launched for you)

Every rank builds the same policy (same seed), reads the same shuffled order of each epoch and
takes its contiguous share of every global batch (`train.batch_size` stays the global batch),
so the data order does not depend on the number of processes and a run resumes under another
world size. DDP averages the gradients; BatchNorm statistics are taken over the global batch
(`torch.nn.SyncBatchNorm` on GPU; on CPU, where that module refuses to run, `GlobalBatchNorm`
below does the same with a differentiable all-reduce). Rank 0 alone writes the run folder,
logs and draws the progress bar; the loss sums are all-reduced so its metrics are global.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from d2bc.errors import D2BCError


@dataclass(frozen=True)
class World:
    """This process's place among the training processes (torchrun's environment)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    @classmethod
    def from_env(cls) -> World:
        try:
            size = int(os.environ.get("WORLD_SIZE", "1"))
            rank = int(os.environ.get("RANK", "0"))
            local = int(os.environ.get("LOCAL_RANK", str(rank)))
        except ValueError as exc:
            raise D2BCError(f"WORLD_SIZE/RANK/LOCAL_RANK must be integers ({exc})") from None
        return cls(rank, size, local)


def start(world: World, device: torch.device) -> torch.device:
    """Join the process group; returns this rank's device (cuda:LOCAL_RANK on GPU)."""
    if not world.distributed:
        return device
    if device.type == "cuda":
        device = torch.device("cuda", world.local_rank)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return device


def stop(world: World) -> None:
    if world.distributed and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def abort(world: World) -> None:
    """Leave the process group after an error (no barrier: the other ranks may be gone)."""
    if world.distributed and dist.is_initialized():
        dist.destroy_process_group()


def barrier(world: World) -> None:
    if world.distributed:
        dist.barrier()


def all_reduce_sum(values: torch.Tensor, world: World) -> torch.Tensor:
    if world.distributed:
        dist.all_reduce(values)
    return values


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics cover every rank's batch (CPU and gloo included).

    Mean and variance come from all-reduced sums of x and x^2 over the batch (and any trailing
    dimensions); `torch.distributed.nn.functional.all_reduce` carries the gradient back to every
    rank, so the backward pass is that of BatchNorm on the global batch. Evaluation uses the
    running statistics like any BatchNorm, and the state dict is BatchNorm's.
    """

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        dims = [0, *range(2, x.dim())]
        xf = x.float()
        count = torch.tensor([xf.numel() / xf.shape[1]], dtype=torch.float32, device=x.device)
        packed = all_reduce(torch.cat([xf.sum(dims), (xf * xf).sum(dims), count]))
        channels = x.shape[1]
        n = packed[-1]
        mean = packed[:channels] / n
        var = (packed[channels : 2 * channels] / n - mean * mean).clamp_min(0.0)
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                assert self.running_var is not None and self.num_batches_tracked is not None
                self.num_batches_tracked += 1
                m = (
                    self.momentum
                    if self.momentum is not None
                    else 1.0 / float(self.num_batches_tracked)
                )
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                unbiased = var.detach() * n / (n - 1).clamp_min(1.0)
                self.running_var.mul_(1 - m).add_(unbiased, alpha=m)
        shape = [1, channels] + [1] * (x.dim() - 2)
        y = (xf - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y.to(x.dtype)


def synchronise_batchnorm(module: nn.Module, device: torch.device) -> nn.Module:
    """Every BatchNorm of `module` made global across ranks, weights and statistics kept."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in module.named_children():
        if isinstance(child, nn.modules.batchnorm._BatchNorm) and not isinstance(
            child, GlobalBatchNorm
        ):
            norm = GlobalBatchNorm(child.num_features, child.eps, child.momentum, child.affine,
                                   child.track_running_stats)  # fmt: skip
            norm.load_state_dict(child.state_dict())
            norm.to(next(iter(child.state_dict().values())).device)
            norm.train(child.training)
            setattr(module, name, norm)
        else:
            synchronise_batchnorm(child, device)
    return module


class PolicyLoss(nn.Module):
    """The policy's training loss as a module, so DistributedDataParallel can wrap it (DDP
    hooks into `forward`; the policy's own seam is `loss`)."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor], alpha: float) -> dict[str, Any]:
        return self.policy.loss(batch, alpha)  # type: ignore[operator]


def wrap(policy: nn.Module, world: World, device: torch.device) -> nn.Module:
    """The module the training step calls: the loss, under DDP when distributed."""
    loss = PolicyLoss(policy)
    if not world.distributed:
        return loss
    from torch.nn.parallel import DistributedDataParallel

    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(loss, device_ids=ids)


def launch(nproc: int, argv: list[str]) -> int:
    """`d2bc train ... --nproc N`: the same command under torchrun with N local processes."""
    if nproc < 1:
        raise D2BCError(f"--nproc {nproc} is invalid: expected at least 1 process")
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc-per-node={nproc}", "-m", "d2bc", *argv]  # fmt: skip
    return subprocess.call(command)
