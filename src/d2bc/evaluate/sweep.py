"""Checkpoint sweeps: every checkpoint of every run, all its rollouts together, resumable.

Each finished (stage, run, epoch, town) appends one JSON line per rollout to `rollouts.jsonl`
and saves the trajectories to `trajectories/<run>/<stage>-<town>-epoch_NNNN.npz`; a restarted
sweep skips what the log already holds (a half-written last line is ignored and rewritten).
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from d2bc.config import RunConfig
from d2bc.evaluate.rollouts import Rollout
from d2bc.train.trainer import list_checkpoints


@dataclass(frozen=True)
class Checkpoint:
    method: str
    run: str  # the run folder's name
    epoch: int
    path: Path


def run_checkpoints(run_dir: Path, method_of: Callable[[RunConfig], str]) -> list[Checkpoint]:
    manifest = json.loads((run_dir / "config.json").read_text())
    method = method_of(RunConfig.from_dict(manifest["run"], str(run_dir / "config.json")))
    return [Checkpoint(method, run_dir.name, e, p) for e, p in list_checkpoints(run_dir)]


class RolloutLog:
    """The append-only record of a sweep, one JSON object per rollout."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.path = out / "rollouts.jsonl"
        self.rows: list[dict[str, Any]] = []
        if self.path.is_file():
            lines = self.path.read_text().splitlines()
            good = []
            for line in lines:
                try:
                    self.rows.append(json.loads(line))
                    good.append(line)
                except json.JSONDecodeError:
                    break  # a crash mid-write: drop the torn line and what follows
            if len(good) != len(lines):
                self._rewrite(good)

    def _rewrite(self, lines: list[str]) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text("".join(line + "\n" for line in lines))
        tmp.replace(self.path)

    @staticmethod
    def key(stage: str, run: str, epoch: int, town: str) -> tuple[str, str, int, str]:
        return stage, run, int(epoch), town

    def done(self) -> set[tuple[str, str, int, str]]:
        return {self.key(r["stage"], r["run"], r["epoch"], r["town"]) for r in self.rows}

    def add(
        self, stage: str, ckpt: Checkpoint, town: str, rollouts: list[Rollout], extra: dict
    ) -> list[dict]:
        trajectories = self.out / "trajectories" / ckpt.run
        trajectories.mkdir(parents=True, exist_ok=True)
        name = f"{stage}-{town}-epoch_{ckpt.epoch:04d}.npz"
        tmp = trajectories / f".{name}"
        with open(tmp, "wb") as f:
            np.savez_compressed(f, *[r.trajectory for r in rollouts])
        tmp.replace(trajectories / name)
        rows = [
            {
                "stage": stage,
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
                "end_x": round(float(r.trajectory[-1, 0]), 2),
                "end_y": round(float(r.trajectory[-1, 1]), 2),
                "trajectory": f"trajectories/{ckpt.run}/{name}#arr_{i}",
                **extra,
            }
            for i, r in enumerate(rollouts)
        ]
        with open(self.path, "a") as f:
            f.write("".join(json.dumps(row) + "\n" for row in rows))
            f.flush()
            os.fsync(f.fileno())
        self.rows += rows
        return rows

    def select(self, stage: str, town: str | None = None) -> list[dict]:
        return [r for r in self.rows if r["stage"] == stage and town in (None, r["town"])]


def load_trajectory(out: Path, reference: str) -> np.ndarray:
    """The trajectory a row's `trajectory` field ("file.npz#arr_i") points to."""
    file, _, key = reference.partition("#")
    with np.load(out / file) as data:
        return data[key]


def sweep(
    log: RolloutLog,
    stage: str,
    checkpoints: Iterable[Checkpoint],
    towns: Iterable[str],
    evaluate: Callable[[Checkpoint, str], tuple[list[Rollout], dict]],
    progress: bool = True,
) -> None:
    """Evaluate every (checkpoint, town) the log does not hold yet, recording each as it ends."""
    done = log.done()
    todo = [
        (c, t) for c in checkpoints for t in towns if log.key(stage, c.run, c.epoch, t) not in done
    ]
    bar = tqdm(todo, desc=f"{stage} sweep", disable=not progress, unit="ckpt")
    for ckpt, town in bar:
        bar.set_postfix_str(f"{ckpt.run} epoch {ckpt.epoch} {town}")
        rollouts, extra = evaluate(ckpt, town)
        log.add(stage, ckpt, town, rollouts, extra)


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
