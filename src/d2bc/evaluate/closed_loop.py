"""The closed-loop junction probe: the junction probe on the frames a policy reaches itself.

The open-loop probe (`d2bc.evaluate.probe`) asks what a policy would do on the expert's
frames. Closed loop, the car reaches a junction at its own speed, offset and heading, and
acts on one fresh sample every step. This module watches ordinary rollouts (the rollouts
are exactly those of the protocol driven; watching draws no random numbers) and, whenever a
car comes within `settle_m` of a junction approach's entry, follows it through the
approach's window with one expert per exit, each on its own route from the car's lane:

    pass        one car's way through one approach: from where the watcher first finds the
                car on the approach's lead (`settle_m`) until it is `after_m` past the entry
    frame       a step of a pass from `before_m` before the entry to `after_m` past it: the
                observation the policy acted on, the steering it executed, and what each
                exit's expert would steer from that very state (the modes, as open loop)
    executed    the steering the car acted on, classified like one sample of the frame
    switches    per pass: how often the executed steering moved from one exit's mode to
                another's (frames in no mode skipped). A policy whose samples split between
                the exits but that draws afresh every step can flip between them, and on
                average drive between them: the open-loop probe cannot see this
    outcome     the exit whose route the car is nearest when it leaves the window; "lost"
                when it gets `LOST_M` from every exit's route first; "ended:<ending>" when
                the rollout ended inside the pass; "horizon" when the rollout's steps ran out

The experts start with the pass, so their PID history spans the steps before the window
(as in the open-loop probe, whose experts follow from 40 m before). After the rollouts the
decisive frames get the open-loop probe's samples (`policy_steerer`) and classification
(`classify`). There are no ambiguous frames: closed loop there is no second recording to
compare with. This is this project's diagnostic (not the paper's).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.junctions import Approach, extend, junction_approaches
from d2bc.envs.driving.routes import route_from_nodes
from d2bc.envs.driving.town import Town
from d2bc.errors import D2BCError
from d2bc.evaluate.probe import CATEGORIES, ProbeConfig, ProbeFrames, classify, decisive, subset

KINDS = ("left", "right", "straight")  # the column order of ProbeFrames.references
MODE_COLUMNS = 3  # CATEGORIES[:3] are the exits' modes
LOST_M = 6.0  # a car this far from every exit's route has left the approach (half a road)


def approach_leads(town: Town, approaches: tuple[Approach, ...], metres: float) -> dict:
    """node -> (approach index, lane nodes from it to the entry) for every lane node within
    `metres` before an approach's entry (walking predecessors up to the previous junction);
    a node on two leads keeps the shorter."""
    graph, xy, junction = town.graph, town.lanes.xy, town.lanes.junction
    leads: dict[int, tuple[int, tuple[int, ...], float]] = {}
    for index, approach in enumerate(approaches):
        stack = [(approach.entry, (approach.entry,), 0.0)]
        while stack:
            node, path, dist = stack.pop()
            if node not in leads or dist < leads[node][2]:
                leads[node] = (index, path, dist)
            for before in graph.predecessors(node):
                step = float(np.hypot(*(xy[before] - xy[node])))
                if not junction[before] and before not in path and dist + step <= metres:
                    stack.append((before, (before, *path), dist + step))
    return {node: (index, path) for node, (index, path, _) in leads.items()}


@dataclass
class _Pass:
    env: int
    approach: int
    experts: dict[str, PIDExpert]
    entry_s: dict[str, float]
    frames: list[int] = field(default_factory=list)  # indices into the recorder's frames
    outcome: str = ""


class JunctionRecorder:
    """Watches one `rollout` of a vector of route-free cars (see the module docstring).

    Use `rollout(..., watch=recorder)`; afterwards `frames()` gives the decisive frames (as
    `ProbeFrames`, `exit_kind` holding each frame's pass outcome) and `passes` every pass."""

    def __init__(self, town: Town, config: ProbeConfig, settle_m: float = 15.0) -> None:
        if settle_m < config.before_m:
            raise D2BCError(f"closed-loop probe: settle_m {settle_m} must be at least "
                            f"before_m {config.before_m}")  # fmt: skip
        self.town, self.config = town, config
        self.approaches = junction_approaches(town)
        self.leads = approach_leads(town, self.approaches, settle_m)
        self.passes: list[_Pass] = []
        self._open: dict[int, _Pass] = {}
        self._last: dict[int, int] = {}  # car -> the approach of its latest pass
        self._done: np.ndarray | None = None
        self._obs: list[np.ndarray] = []
        self._executed: list[float] = []
        self._along: list[float] = []
        self._refs: list[list[float]] = []
        self._pass_of: list[int] = []

    # --------------------------------------------------------------- the rollout's hooks
    def wrap(self, decide: Callable[[np.ndarray], np.ndarray], envs) -> Callable:
        """`decide` that also records, for every running car, the state it acts from."""
        self._envs = envs
        self._done = np.zeros(envs.num_envs, bool)

        def watched(obs: np.ndarray) -> np.ndarray:
            actions = decide(obs)
            for i, env in enumerate(envs.envs):
                if not self._done[i]:
                    self._watch(i, env, obs[i], float(actions[i, 0]))
            return actions

        return watched

    def on_step(self, t: int, frames, done: np.ndarray) -> None:
        for i in np.flatnonzero(done & ~self._done):
            if i in self._open:
                self._close(self._open.pop(i), "ended")
        self._done = done.copy()

    # ----------------------------------------------------------------------- recording
    def _watch(self, i: int, env, obs: np.ndarray, executed: float) -> None:
        state = env.state
        current = self._open.get(i)
        if current is None:
            current = self._start(i, state)
            if current is None:
                return
        refs = {k: float(e.act(state)[0]) for k, e in current.experts.items()}
        off = {k: _off_route(e, state) for k, e in current.experts.items()}
        nearest = min(off, key=off.__getitem__)
        if off[nearest] > LOST_M:  # on none of the exits' routes: the pass is over
            self._close(self._open.pop(i), "lost")
            return
        expert = current.experts[nearest]
        along = float(expert.cumulative[expert.progress]) - current.entry_s[nearest]
        if along > self.config.after_m:
            self._close(self._open.pop(i), nearest)
            return
        if along >= -self.config.before_m:
            current.frames.append(len(self._obs))
            self._obs.append(np.array(obs, copy=True))
            self._executed.append(executed)
            self._along.append(along)
            self._refs.append([refs.get(k, math.nan) for k in KINDS])
            self._pass_of.append(-1)  # numbered when the pass closes

    def _start(self, i: int, state) -> _Pass | None:
        try:
            node = self.town.nearest_node(state.x, state.y, state.yaw)
        except D2BCError:  # off every lane: nothing to follow
            return None
        if node not in self.leads:
            self._last.pop(i, None)
            return None
        index, path = self.leads[node]
        if self._last.get(i) == index:  # just closed: not the same approach again at once
            return None
        self._last[i] = index
        approach = self.approaches[index]
        rng = np.random.default_rng([self.config.seed, index, len(self.passes)])
        experts, entry_s = {}, {}
        for m in approach.exits:
            nodes = extend(self.town, [*path, *m.nodes[1:]], self.config.onward_m, rng, True)
            route = route_from_nodes(self.town, nodes)
            experts[m.kind] = PIDExpert(route.xy)
            entry_s[m.kind] = float(route.cumulative[route.nodes.index(approach.entry)])
        self._open[i] = _Pass(i, index, experts, entry_s)
        return self._open[i]

    def _close(self, done: _Pass, outcome: str) -> None:
        done.outcome = outcome
        # the pass ids recorded while it was open were provisional: renumber its frames
        for f in done.frames:
            self._pass_of[f] = len(self.passes)
        self.passes.append(done)

    # ------------------------------------------------------------------------- results
    def finish(self, endings: list[str]) -> None:
        """Close the passes still open at the horizon and name how each "ended" pass ended
        (`endings[i]`: rollout i's ending)."""
        for i in sorted(self._open):
            self._close(self._open.pop(i), "horizon")
        for p in self.passes:
            if p.outcome == "ended":
                p.outcome = f"ended:{endings[p.env]}"

    def frames(self) -> tuple[ProbeFrames, np.ndarray, np.ndarray]:
        """The decisive frames, their executed steering (F,) and pass index (F,)."""
        refs = np.asarray(self._refs, np.float64).reshape(-1, 3)
        outcome = np.array([self.passes[p].outcome for p in self._pass_of], dtype=object)
        frames = ProbeFrames(
            self.town.name,
            list(self.approaches),
            np.stack(self._obs) if self._obs else np.zeros((0, 1, 1, 1), np.uint8),
            np.array([self.passes[p].approach for p in self._pass_of], np.int64),
            outcome.astype(str) if len(outcome) else np.zeros(0, str),
            np.asarray(self._along, np.float64),
            refs,
            np.zeros(len(refs), bool),
        )
        keep = decisive(refs, self.config.min_gap)
        return (
            subset(frames, keep),
            np.asarray(self._executed, np.float64)[keep],
            np.asarray(self._pass_of, np.int64)[keep],
        )


def _off_route(expert: PIDExpert, state) -> float:
    """Metres from the car to the point the expert follows (its progress along its route)."""
    x, y = expert.route[expert.progress]
    return math.hypot(state.x - x, state.y - y)


def executed_categories(executed: np.ndarray, references: np.ndarray, band: float) -> np.ndarray:
    """(F,) the category index (into CATEGORIES) of each frame's executed steering."""
    shares = classify(executed[:, None], references, band)
    return shares.argmax(1)


def switches(categories: np.ndarray) -> int:
    """Changes from one exit's mode to another's along a pass (frames in no mode skipped)."""
    modes = [c for c in categories if c < MODE_COLUMNS]
    return sum(a != b for a, b in itertools.pairwise(modes))


def pass_rows(
    recorder: JunctionRecorder, executed: np.ndarray, pass_of: np.ndarray, references: np.ndarray
) -> list[dict]:
    """One row per pass with decisive frames: approach, outcome, frames, the executed
    steering's category shares and its mode switches."""
    cats = executed_categories(executed, references, recorder.config.band)
    rows = []
    for p in np.unique(pass_of):
        mine = cats[pass_of == p]
        the_pass = recorder.passes[int(p)]
        approach = recorder.approaches[the_pass.approach]
        row = {"pass": int(p), "env": the_pass.env, "approach": approach.name,
               "t_stem": approach.t_stem, "outcome": the_pass.outcome, "frames": len(mine)}  # fmt: skip
        row.update({f"executed_{c}": round(float(np.mean(mine == k)), 4)
                    for k, c in enumerate(CATEGORIES)})  # fmt: skip
        row["switches"] = int(switches(mine))
        rows.append(row)
    return rows


def summary(rows: list[dict], t_stems_only: bool = False) -> dict:
    """Passes pooled: how many, how they ended, executed shares and switches (per pass)."""
    chosen = [r for r in rows if r["t_stem"] or not t_stems_only]
    out: dict = {"passes": len(chosen), "frames": sum(r["frames"] for r in chosen)}
    if not chosen:
        return out
    out["ended_in_window"] = sum(r["outcome"].startswith("ended") for r in chosen)
    for c in ("averaging", "outside"):
        out[f"executed_{c}"] = round(float(np.mean([r[f"executed_{c}"] for r in chosen])), 4)
    out["executed_in_mode"] = round(
        float(
            np.mean([sum(r[f"executed_{c}"] for c in CATEGORIES[:MODE_COLUMNS]) for r in chosen])
        ),
        4,
    )
    out["switches_per_pass"] = round(float(np.mean([r["switches"] for r in chosen])), 3)
    out["passes_with_a_switch"] = sum(r["switches"] > 0 for r in chosen)
    return out
