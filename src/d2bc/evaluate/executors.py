"""Where a sweep's (checkpoint, town) evaluations run: in this process, or on a Ray cluster.

The sweep hands an executor its evaluator and the list of work items still to do; the executor
yields each item with its result as soon as it is finished, and the sweep (the driver, this
process) alone appends it to `rollouts.jsonl`. So the log stays the single record, a rerun
resumes from it unchanged, and a result reaches it exactly once however often a task ran.

    sweep (driver)                         RayExecutor
      todo = [(ckpt, town), ...]  ──────>  N actors (`SweepWorker`), each built once from the
      for item, result in run():           pickled evaluator: towns loaded once, policy on the
          log.add(item, result)   <──────  worker's own device; a dead worker is restarted and
                                           its task retried (`max_retries`)

The evaluator decides each result from its checkpoint and seed alone, so Ray's results are the
in-process results, bit for bit, given the same number of CPU threads per process (each worker
uses `threads_per_worker`, 1 by default: the PyTorch CPU kernels may round differently with
another thread count).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any, Protocol

from d2bc.errors import D2BCError

EXECUTORS = ("local", "ray")


class Executor(Protocol):
    def run(self, evaluate: Any, items: Sequence[Any]) -> Iterator[tuple[Any, Any]]:
        """Yield (item, evaluate(*item)) for every item, in any order."""
        ...


class LocalExecutor:
    """One item after another in this process (the default: no service needed)."""

    def run(self, evaluate: Any, items: Sequence[Any]) -> Iterator[tuple[Any, Any]]:
        for item in items:
            yield item, evaluate(*item)


class SweepWorker:
    """A Ray actor holding one evaluator (and so its towns and routes) for many tasks."""

    def __init__(self, evaluate: Any, threads: int) -> None:
        import torch

        torch.set_num_threads(threads)
        self.evaluate = evaluate

    def run(self, index: int, item: tuple) -> tuple[int, Any]:
        return index, self.evaluate(*item)


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise D2BCError(
            "--executor ray needs Ray: pip install 'd2bc[distributed]' (or pip install ray)"
        ) from None
    return ray


class RayExecutor:
    """Each item is one Ray task on a pool of `workers` actors.

    `address`: an existing cluster ("auto" or "ray://host:port"); None starts a local instance
    for this process (`num_cpus` CPUs). A worker process that dies is restarted and its task
    retried up to `max_retries` times; only finished results come back to the driver.
    """

    def __init__(
        self,
        address: str | None = None,
        workers: int | None = None,
        max_retries: int = 3,
        threads_per_worker: int = 1,
        num_cpus: int | None = None,
    ) -> None:
        if workers is not None and workers < 1:
            raise D2BCError(f"--workers {workers} is invalid: expected at least 1")
        self.ray = import_ray()
        self.address, self.workers, self.max_retries = address, workers, max_retries
        self.threads, self.num_cpus = threads_per_worker, num_cpus

    def _ensure_started(self) -> None:
        if self.ray.is_initialized():
            return
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if self.address is None:
            kwargs["num_cpus"] = self.num_cpus or os.cpu_count() or 1
        self.ray.init(address=self.address, **kwargs)

    def run(self, evaluate: Any, items: Sequence[Any]) -> Iterator[tuple[Any, Any]]:
        if not items:
            return
        self._ensure_started()
        ray = self.ray
        resources = ray.cluster_resources()
        cpus = max(1, int(resources.get("CPU", 1)) // self.threads)
        count = min(len(items), self.workers or cpus)
        gpus = float(resources.get("GPU", 0.0))
        actor = ray.remote(
            num_cpus=self.threads,
            num_gpus=min(1.0, gpus / count) if gpus else 0,
            max_restarts=self.max_retries,
            max_task_retries=self.max_retries,
        )(SweepWorker)
        evaluate_ref = ray.put(evaluate)
        pool = [actor.remote(evaluate_ref, self.threads) for _ in range(count)]
        pending: dict[Any, Any] = {}  # task -> the actor running it
        queue = list(enumerate(items))
        idle = list(pool)
        try:
            while queue or pending:
                while queue and idle:
                    worker, (index, item) = idle.pop(), queue.pop(0)
                    pending[worker.run.remote(index, item)] = worker
                ready, _ = ray.wait(list(pending), num_returns=1)
                ref = ready[0]
                worker = pending.pop(ref)
                try:
                    index, result = ray.get(ref)
                except ray.exceptions.RayActorError as error:
                    raise D2BCError(
                        f"a Ray sweep worker died more than {self.max_retries} times "
                        f"({type(error).__name__}); finished results are in the log, rerun to "
                        "resume"
                    ) from None
                idle.append(worker)
                yield items[index], result
        finally:
            for worker in pool:
                ray.kill(worker)


def check_executor(name: str, address: str | None, workers: int | None) -> None:
    """Refuse a bad executor choice before any work (a missing Ray included)."""
    if name not in EXECUTORS:
        raise D2BCError(f"--executor {name!r} is unknown: expected one of {EXECUTORS}")
    if name == "local" and (address is not None or workers is not None):
        raise D2BCError("--address and --workers are options of --executor ray")
    if workers is not None and workers < 1:
        raise D2BCError(f"--workers {workers} is invalid: expected at least 1")
    if name == "ray":
        import_ray()


def make_executor(
    name: str, address: str | None = None, workers: int | None = None
) -> LocalExecutor | RayExecutor:
    check_executor(name, address, workers)
    return LocalExecutor() if name == "local" else RayExecutor(address=address, workers=workers)
