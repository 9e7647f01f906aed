"""Checkpoint sweeps: every checkpoint of every run, all its rollouts together, resumable.

Each finished (group, run, epoch, town) appends one JSON line per rollout to `rollouts.jsonl`
and saves the trajectories to `trajectories/<run>/<group>-<town>-epoch_NNNN.npz`; a restarted
sweep skips what the log already holds for the same weights and settings (a group cut short by
a kill is dropped and redone).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from d2bc.compat import upgrade_rollout_row
from d2bc.config import RunConfig
from d2bc.errors import D2BCError
from d2bc.evaluate.executors import Executor, LocalExecutor
from d2bc.evaluate.rollouts import Rollout
from d2bc.files import (
    append_jsonl,
    atomic_path,
    read_jsonl,
    remove_leftovers,
    rewrite_jsonl,
    sha256_json,
)
from d2bc.hardware import resolve_device
from d2bc.policies.io import results_identity
from d2bc.policies.registry import method_name
from d2bc.progress import tqdm
from d2bc.runs import RunDir


@dataclass(frozen=True)
class Checkpoint:
    method: str
    run: str  # the run folder's name
    epoch: int
    path: Path


def run_checkpoints(
    run_dir: Path, table_name: Callable[[RunConfig], str] | None = None
) -> list[Checkpoint]:
    """Every saved checkpoint of a training run folder, or an error saying what `run_dir` is;
    `table_name` names the run's method in tables (default: the registry's method name)."""
    if not run_dir.is_dir():
        raise D2BCError(f"{run_dir}: no such run folder (expected the --out of `d2bc train`)")
    if (run_dir / "model.safetensors").is_file():
        raise D2BCError(
            f"{run_dir}: is a saved policy, not a training run; give the run folder that "
            "holds config.json and checkpoints/"
        )
    run = RunDir(run_dir)
    config = run.config()
    method = table_name(config) if table_name else method_name(config.policy.kind)
    found = [Checkpoint(method, run.name, e, p) for e, p in run.checkpoints()]
    if not found:
        raise D2BCError(f"{run_dir / 'checkpoints'}: no saved checkpoints in this run yet")
    return found


def select_checkpoints(
    runs: list[Path],
    epochs: Collection[int] | None,
    table_name: Callable[[RunConfig], str] | None = None,
) -> list[Checkpoint]:
    """The checkpoints of `runs` at `epochs` (every one when None), or one error that names the
    epochs asked for and those the runs hold."""
    found = [c for run in runs for c in run_checkpoints(Path(run), table_name)]
    if not found:
        raise D2BCError("no run folders given (expected the --out of `d2bc train`)")
    wanted = None if epochs is None else set(epochs)
    chosen = [c for c in found if wanted is None or c.epoch in wanted]
    if not chosen:
        held = sorted({c.epoch for c in found})
        raise D2BCError(
            f"--epochs {' '.join(map(str, sorted(epochs)))}: no such checkpoint in "
            f"{', '.join(str(r) for r in runs)}; they hold epochs {' '.join(map(str, held))}"
        )
    return chosen


# What every rollout row holds (d2bc 0.1's rows included): checked when a log is opened, so a
# damaged or foreign rollouts.jsonl is one error naming the line, not a KeyError in a report.
ROW_SCHEMA = {"group": str, "method": str, "run": str, "epoch": int, "town": str,
              "rollout": int, "distance_m": float, "completion": float, "ending": str}  # fmt: skip


class RolloutLog:
    """The append-only record of a sweep, one JSON object per rollout.

    The rollouts of one group (sweep, transfer, multistart...), run, epoch and town are written together; each row carries the
    group's size (`of`) and a `fingerprint` of what produced it: the checkpoint's weights
    (sha256) and the evaluation settings (protocol, termination, sampler, horizon, seed, routes).
    A group cut short by a kill is dropped on open and evaluated again; a result with another
    fingerprint is never taken for this one.
    """

    def __init__(self, out: Path) -> None:
        self.out = out
        self.path = out / "rollouts.jsonl"
        rows, torn = read_jsonl(self.path)
        rows = [upgrade_rollout_row(row) for row in rows]
        for line, row in enumerate(rows, 1):
            self._check_row(row, line)
        groups: dict[tuple, list[dict]] = defaultdict(list)
        for row in rows:
            groups[self.row_key(row)].append(row)
        complete = {k for k, g in groups.items() if len(g) == int(g[0].get("of", len(g)))}
        self.rows = [r for r in rows if self.row_key(r) in complete]
        if torn or len(self.rows) != len(rows):
            rewrite_jsonl(self.path, self.rows)

    def _check_row(self, row: dict, line: int) -> None:
        for name, kind in ROW_SCHEMA.items():
            value = row.get(name)
            ok = (
                isinstance(value, int | float) and not isinstance(value, bool)
                if kind is float
                else isinstance(value, kind) and not isinstance(value, bool)
            )
            if not ok:
                raise D2BCError(
                    f"{self.path}: line {line}, {name} = {value!r}: expected "
                    f"{ {str: 'a string', int: 'a whole number', float: 'a number'}[kind] } "
                    "(a row d2bc did not write; evaluate into another --out)"
                )

    @staticmethod
    def key(group: str, run: str, epoch: int, town: str) -> tuple[str, str, int, str]:
        return group, run, int(epoch), town

    def row_key(self, row: dict) -> tuple[str, str, int, str]:
        return self.key(row["group"], row["run"], row["epoch"], row["town"])

    def done(self) -> dict[tuple[str, str, int, str], str]:
        """key -> the fingerprint of its recorded result ("" for rows of d2bc 0.1)."""
        return {self.row_key(r): r.get("fingerprint", "") for r in self.rows}

    def add(
        self,
        group: str,
        ckpt: Checkpoint,
        town: str,
        rollouts: list[Rollout],
        extra: dict,
        fingerprint: str = "",
    ) -> list[dict]:
        trajectories = self.out / "trajectories" / ckpt.run
        trajectories.mkdir(parents=True, exist_ok=True)
        name = f"{group}-{town}-epoch_{ckpt.epoch:04d}.npz"
        with atomic_path(trajectories / name) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, *[r.trajectory for r in rollouts])
        rows = [
            {
                "group": group,
                "method": ckpt.method,
                "run": ckpt.run,
                "epoch": ckpt.epoch,
                "town": town,
                "rollout": i,
                "route": r.route,
                "distance_m": round(r.distance, 3),
                "completion": round(r.completion, 4),
                "route_completion": round(r.route_completion, 4),
                "ending": r.ending,
                "infraction": r.infraction or "",
                "steps": r.steps,
                "steer_jitter": round(r.steer_jitter, 5),
                "outside_lane_steps": r.outside_lane_steps,
                "wrong_lane_steps": r.wrong_lane_steps,
                "kerb_distance_m": None
                if r.kerb_distance_m is None
                else round(r.kerb_distance_m, 3),
                "end_junction": r.end_junction,
                "ended_at": r.ended_at,
                "paper_ending": r.paper_ending,
                "paper_completion": round(r.paper_completion, 4),
                "paper_route_completion": round(r.paper_route_completion, 4),
                "paper_distance_m": round(r.paper_distance, 3),
                "paper_end_x": round(r.paper_end_xy[0], 2),
                "paper_end_y": round(r.paper_end_xy[1], 2),
                "paper_ended_at": r.paper_ended_at,
                "end_x": round(float(r.trajectory[-1, 0]), 2),
                "end_y": round(float(r.trajectory[-1, 1]), 2),
                "trajectory": f"trajectories/{ckpt.run}/{name}#arr_{i}",
                **extra,
                "of": len(rollouts),
                "fingerprint": fingerprint,
            }
            for i, r in enumerate(rollouts)
        ]
        append_jsonl(self.path, rows)
        self.rows += rows
        return rows

    def select(self, group: str, town: str | None = None) -> list[dict]:
        return [r for r in self.rows if r["group"] == group and town in (None, r["town"])]


def load_trajectory(out: Path, reference: str) -> np.ndarray:
    """The trajectory a row's `trajectory` field ("file.npz#arr_i") points to."""
    file, _, key = reference.partition("#")
    with np.load(out / file) as data:
        return data[key]


class Evaluator(Protocol):
    """Rolls out one checkpoint in one town; `settings` is everything besides the weights that
    decides the result (it goes into the fingerprint)."""

    def __call__(self, ckpt: Checkpoint, town: str) -> tuple[list[Rollout], dict]: ...

    def settings(self, town: str) -> dict[str, Any]: ...


def fingerprint(group: str, ckpt: Checkpoint, town: str, settings: dict[str, Any]) -> str:
    """What decides a (group, checkpoint, town) result. An evaluator that replaces the saved
    inference precision says so in `settings["inference_precision"]`; it then stands in the
    policy's identity, as if saved with the policy."""
    settings = dict(settings)
    override = settings.pop("inference_precision", None)
    policy = results_identity(ckpt.path, resolve_device("auto"), override)
    # The key stays "stage" (the group's name before d2bc 0.2), so earlier results are reused.
    return sha256_json({"stage": group, "town": town, **policy, "settings": settings})


def sweep(
    log: RolloutLog,
    group: str,
    checkpoints: Iterable[Checkpoint],
    towns: Iterable[str],
    evaluate: Evaluator,
    progress: bool = True,
    executor: Executor | None = None,
) -> None:
    """Evaluate every (checkpoint, town) the log does not hold yet, recording each as it ends
    (the `executor` runs them: in this process by default, or on Ray). A recorded result from
    other weights or settings is refused before any work starts."""
    for folder in (log.out, *(log.out / "trajectories").glob("*")):
        remove_leftovers(folder)  # what a killed sweep left half-written
    done = log.done()
    todo = []
    for ckpt in checkpoints:
        for town in towns:
            key = log.key(group, ckpt.run, ckpt.epoch, town)
            wanted = fingerprint(group, ckpt, town, evaluate.settings(town))
            if key not in done:
                todo.append((ckpt, town, wanted))
            elif done[key] != wanted:
                raise D2BCError(
                    f"{log.path}: holds {group} results for {ckpt.run} epoch {ckpt.epoch} in "
                    f"{town} from other weights or evaluation settings (seed, preset, horizon, "
                    "routes, sampler, guidance, inference precision, or an earlier d2bc's noise "
                    "stream); "
                    "evaluate into a new --out, or "
                    "delete that folder to redo it"
                )
    wanted_of = {(ckpt, town): wanted for ckpt, town, wanted in todo}
    bar = tqdm(total=len(todo), desc=f"{group} sweep", disable=not progress, unit="ckpt")
    items = [(ckpt, town) for ckpt, town, _ in todo]
    for (ckpt, town), (rollouts, extra) in (executor or LocalExecutor()).run(evaluate, items):
        log.add(group, ckpt, town, rollouts, extra, wanted_of[(ckpt, town)])
        bar.set_postfix_str(f"{ckpt.run} epoch {ckpt.epoch} {town}", refresh=False)
        bar.update(1)
    bar.close()


def checkpoint_means(rows: Iterable[dict], metric: str = "distance_m") -> dict[tuple, list[float]]:
    """(method, run, epoch) -> the metric of each rollout."""
    values: dict[tuple, list[float]] = defaultdict(list)
    for r in rows:
        values[(r["method"], r["run"], int(r["epoch"]))].append(float(r[metric]))
    return values


def top_checkpoints(
    rows: Iterable[dict], k: int = 5, per_run: bool = False
) -> dict[str, list[tuple[str, int]]]:
    """Per method, the k (run, epoch) with the highest mean distance, best first; with
    `per_run`, the k best of each trained model (the paper's route-free selection), runs in
    name order. Ties go to the earlier epoch, then the run name, so the selection is
    deterministic.
    """
    groups: dict[tuple[str, str], list[tuple[float, str, int]]] = defaultdict(list)
    for (method, run, epoch), values in checkpoint_means(rows).items():
        groups[(method, run if per_run else "")].append((float(np.mean(values)), run, epoch))
    top: dict[str, list[tuple[str, int]]] = defaultdict(list)
    for (method, _), items in sorted(groups.items()):
        ranked = sorted(items, key=lambda t: (-t[0], t[2], t[1]))[:k]
        top[method] += [(run, epoch) for _, run, epoch in ranked]
    return dict(top)
