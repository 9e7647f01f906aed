"""Table 5 and the tables that tell a route-conditioned policy's failures apart.

- `route_table`: Table 5 (each method's best epoch) with route completion beside the paper's
  horizon completion, and, where the rollouts ran under another termination variant, the
  paper rule's columns from the same rollouts (`paper_*`: where it would have ended each).
- `ended_table`: where along its route each rollout ended (`envs.driving.manoeuvres`): on a
  straight, at a left or right turn, a crossing, a curve, or near its start.
- `own_route_table`: each method on its own training route (group own-route): a policy that
  cannot drive the route it was trained on fails by compounding error, not generalisation.

Spreads (±) are sample standard deviations over the pooled rollouts.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Sequence

import numpy as np

from d2bc.compat import paper_value, rollout_value
from d2bc.envs.driving.manoeuvres import PLACES
from d2bc.evaluate.driving_score import driving_score
from d2bc.policies.registry import method_order
from d2bc.report import paper_values
from d2bc.report.tables import markdown_table

FINISHED = ("horizon", "route_completed")


def _ordered(names) -> list[str]:
    order = method_order()

    def key(name: str) -> tuple[int, str]:
        base = name.split(" (")[0]
        return (order.index(base) if base in order else len(order), name)

    return sorted(set(names), key=key)


def _sd(values: np.ndarray) -> float:
    return float(values.std(ddof=1)) if len(values) > 1 else 0.0


def _pm(values: np.ndarray, digits: int = 2) -> str:
    return f"{values.mean():.{digits}f} ± {_sd(values):.{digits}f}"


def _column(rows: Sequence[dict], name: str, paper: bool = False) -> np.ndarray:
    get = (lambda r: paper_value(r, f"paper_{name}")) if paper else (lambda r: r.get(name))
    return np.array([float(get(r)) for r in rows], np.float64)


def has_paper_columns(rows: Sequence[dict]) -> bool:
    """The rows ran under another variant and recorded where the paper's rule would have
    ended them: Table 5 then prints both rules' columns."""
    return bool(rows) and all(
        rollout_value(r, "termination") != "paper" and r.get("paper_completion") is not None
        for r in rows
    )


def route_best(rows: Sequence[dict]) -> dict[str, tuple[int, dict[int, list[dict]]]]:
    """Table 5's pick per method: the epoch with the highest mean completion (then distance,
    then the earlier epoch), and the method's rollouts per epoch, pooled over runs and routes."""
    picked = {}
    for method in _ordered(r["method"] for r in rows):
        by_epoch: dict[int, list[dict]] = defaultdict(list)
        for r in rows:
            if r["method"] == method:
                by_epoch[int(r["epoch"])].append(r)

        def score(e: int, groups: dict = by_epoch) -> tuple[float, float, int]:
            items = groups[e]
            return (np.mean([float(r["completion"]) for r in items]),
                    np.mean([float(r["distance_m"]) for r in items]), -e)  # fmt: skip

        picked[method] = (max(by_epoch, key=score), dict(by_epoch))
    return picked


def _first_all_complete(by_epoch: dict[int, list[dict]], paper: bool) -> int | str:
    key = "paper_completion" if paper else "completion"
    get = (lambda r: paper_value(r, key)) if paper else (lambda r: r[key])
    full = [e for e in sorted(by_epoch) if all(float(get(r)) == 1.0 for r in by_epoch[e])]
    return full[0] if full else "never"


def route_table(rows: Sequence[dict]) -> tuple[str, list[dict]]:
    """Table 5 (`route_best` per method): distance, horizon completion and route completion
    under the rollouts' own variant, the first epoch at which every rollout completed, and
    with `has_paper_columns` the same under the paper's rule, then the paper's values."""
    both = has_paper_columns(rows)
    lines, picked = [], []
    for method, (best, by_epoch) in route_best(rows).items():
        items = by_epoch[best]
        d, c = _column(items, "distance_m"), _column(items, "completion")
        rc = _column(items, "route_completion")
        scores = np.array([driving_score(r)["driving_score"] for r in items])
        line = [method, best, _pm(d, 1), _pm(c), _pm(rc),
                f"{scores.mean():.1f} ± {_sd(scores):.1f}", len(d),
                _first_all_complete(by_epoch, False)]  # fmt: skip
        if both:
            line += [_pm(_column(items, "distance_m", True), 1),
                     _pm(_column(items, "completion", True)),
                     _pm(_column(items, "route_completion", True)),
                     _first_all_complete(by_epoch, True)]  # fmt: skip
        paper = paper_values.ROUTE.get(method)
        line += [paper and paper[0], paper and f"{paper[1]:.2f} ± {paper[2]:.2f}",
                 paper and f"{paper[3]:.2f} ± {paper[4]:.2f}"]  # fmt: skip
        lines.append(line)
        picked.append({"method": method, "epoch": best})
    variant = rollout_value(rows[0], "termination") if rows else "paper"
    header = ["method", "epoch", "distance (m)", "completion", "route completion",
              "driving score (LB 1.0 formula)", "rollouts", "first epoch all complete"]  # fmt: skip
    if both:
        header = [*header[:3], f"completion ({variant})", *header[4:]]
        header += ["paper rule: distance (m)", "paper rule: completion",
                   "paper rule: route completion", "paper rule: first epoch all complete"]  # fmt: skip
    header += ["paper epoch", "paper distance", "paper completion"]
    return markdown_table(header, lines), picked


def _places(rows: Sequence[dict], paper: bool) -> Counter:
    counts: Counter = Counter()
    for r in rows:
        ending = paper_value(r, "paper_ending") if paper else r["ending"]
        place = paper_value(r, "paper_ended_at") if paper else r.get("ended_at")
        counts["completed" if ending in FINISHED else (place or "unknown")] += 1
    return counts


def ended_table(rows: Sequence[dict], paper: bool = False) -> str:
    """Per method, at its Table 5 epoch and over every checkpoint of the sweep: how many
    rollouts completed, and where along the route the others ended (`paper`: where the
    paper's rule would have ended them)."""
    if not rows or (paper and not has_paper_columns(rows)):
        return ""
    if any(r.get("ended_at") is None for r in rows):
        return ""  # rows written before d2bc recorded the place
    columns = ["completed", *PLACES]
    lines = []
    for method, (best, by_epoch) in route_best(rows).items():
        for scope, items in ((f"epoch {best}", by_epoch[best]),
                             ("every checkpoint", [r for e in by_epoch.values() for r in e])):  # fmt: skip
            counts = _places(items, paper)
            lines.append([method, scope, len(items), *(counts.get(k, 0) for k in columns)])
    return markdown_table(["method", "checkpoints", "rollouts", *columns], lines)


def own_route_table(own: Sequence[dict], picked: Sequence[dict]) -> str:
    """Each method on its own training route, at its Table 5 epoch and its last epoch:
    distance, route completion, how the rollouts ended and where."""
    if not own:
        return ""
    at = {p["method"]: int(p["epoch"]) for p in picked}
    lines = []
    for method in _ordered(r["method"] for r in own):
        mine = [r for r in own if r["method"] == method]
        last = max(int(r["epoch"]) for r in mine)
        for label, epoch in ((f"Table 5 epoch {at.get(method, '?')}", at.get(method)),
                             (f"last epoch {last}", last)):  # fmt: skip
            items = [r for r in mine if int(r["epoch"]) == epoch]
            if not items or (label.startswith("last") and epoch == at.get(method)):
                continue
            endings = Counter(r["ending"] for r in items)
            places = Counter(r.get("ended_at") or "" for r in items if r["ending"] not in FINISHED)
            lines.append([method, label, len(items), _pm(_column(items, "distance_m"), 1),
                          _pm(_column(items, "route_completion")),
                          ", ".join(f"{k} {v}" for k, v in sorted(endings.items())),
                          ", ".join(f"{k} {v}" for k, v in sorted(places.items())) or "-"])  # fmt: skip
    return markdown_table(["method", "checkpoint", "rollouts", "distance (m)", "route completion",
                           "endings", "where the others ended"], lines)  # fmt: skip
