"""Per-checkpoint statistics of a driving sweep: the analysis behind the report's tables (it
needs the towns' maps for the trajectories' diversity), computed from the tidy rollout log and
the saved trajectories, so it can be rerun at any time, also while a sweep is still running.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from d2bc.compat import rollout_value
from d2bc.envs.driving.diversity import diversity
from d2bc.envs.driving.env import load_town
from d2bc.evaluate.sweep import load_trajectory


def checkpoint_table(out: Path, rows: Sequence[dict], data_dir: str | None, with_diversity: bool):
    """One row per (group, town, run, epoch): distance and completion statistics, how its
    rollouts ended (`endings`, `end_junctions`: counts) and, route-free, the diversity of its
    rollouts' trajectories (which needs the town's map)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["group"], r["town"], r["method"], r["run"], int(r["epoch"]))].append(r)
    table = []
    for (group, town, method, run, epoch), items in sorted(groups.items()):
        d = np.array([float(r["distance_m"]) for r in items])
        c = np.array([float(r["completion"]) for r in items])
        endings = Counter(r["ending"] for r in items)
        entry = {
            "group": group, "town": town, "method": method, "run": run, "epoch": epoch,
            "rollouts": len(items), "distance_mean": d.mean(), "distance_std": d.std(),
            "distance_min": d.min(), "distance_max": d.max(), "completion_mean": c.mean(),
            "completion_std": c.std(), "endings": endings,
            "steer_jitter": float(np.mean([float(r.get("steer_jitter", np.nan)) for r in items])),
            **{k: rollout_value(items[0], k) for k in ("termination", "testbed", "sampler")},
        }  # fmt: skip
        kerb = [rollout_value(r, "kerb_distance_m") for r in items]
        if all(k != "" for k in kerb):  # rows written before the kerb line lack it
            entry["kerb_distance_mean"] = float(np.mean([float(k) for k in kerb]))
        ends = Counter(str(r.get("end_junction", "")) for r in items if r["ending"] != "horizon")
        entry["end_junctions"] = Counter({f"j{k}": v for k, v in ends.items() if k})
        if with_diversity:
            town_obj, _ = load_town(town, data_dir)
            trajectories = [load_trajectory(out, r["trajectory"]) for r in items]
            entry.update(diversity(town_obj, trajectories))
        table.append(entry)
    return table


def csv_rows(table: Sequence[dict]) -> list[dict]:
    """`checkpoint_table` rows as checkpoints.csv writes them: counts as "name:count" words
    (for reading by eye; the report computes from the rows, never from this file)."""

    def words(counts: Counter) -> str:
        return " ".join(f"{k}:{v}" for k, v in sorted(counts.items()))

    return [{**r, "endings": words(r["endings"]), "end_junctions": words(r["end_junctions"])}
            for r in table]  # fmt: skip
