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
    executed    the steering the car acted on, read like one sample of the frame
    switches    per pass: how often the executed steering moved from one exit to another
                (read by `sides`, below; frames between the modes skipped). A policy whose
                samples split between the exits but that draws afresh every step can flip
                between them, and on average drive between them: the open-loop probe
                cannot see this
    outcome     the exit whose route the car is nearest when it leaves the window; "lost"
                when it gets `LOST_M` from every exit's route first; "ended:<ending>" when
                the rollout ended inside the pass; "horizon" when the rollout's steps ran out

The experts start with the pass, so their PID history spans the steps before the window
(as in the open-loop probe, whose experts follow from 40 m before). After the rollouts the
decisive frames (the exits' expert steering at least `min_gap` apart) get the open-loop
probe's samples (`policy_steerer`). Closed loop the experts also correct the car's own
offset (a car left of both routes gets two right-steering references), so a policy that
chooses an exit often steers beyond that exit's band: each value is therefore read by the
exit it chooses (`sides`: its mode, or beyond every mode the outer exit on that side; between
the modes it chooses none), and

    split       per frame: the share of the samples that choose an exit that do not choose
                the frame's majority exit (0: all one way; 0.5: an even split of two)

There are no ambiguous frames: closed loop there is no second recording to compare with.
This is this project's diagnostic (not the paper's). `settle_m` (15 m) and `LOST_M` are this
project's choices, fixed before any policy was probed.
"""

from __future__ import annotations

import itertools
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.junctions import (
    Approach,
    by_stem_coverage,
    extend,
    is_t_stem,
    junction_approaches,
)
from d2bc.envs.driving.routes import route_from_nodes
from d2bc.envs.driving.town import Town
from d2bc.errors import D2BCError
from d2bc.evaluate.probe import (
    CATEGORIES,
    ProbeConfig,
    ProbeFrames,
    ProbeResult,
    along_profile,
    classify,
    decisive,
    subset,
)
from d2bc.evaluate.stats import bootstrap_ci

MODE_COLUMNS = 3  # CATEGORIES[:3] are the exits' modes
KINDS = CATEGORIES[:MODE_COLUMNS]  # the column order of ProbeFrames.references
LOST_M = 6.0  # a car this far from every exit's route has left the approach (half a road)
# Where a pass's window ends past the entry by default (`ProbeConfig.after_m` of a watched
# rollout). Known drivers at Town01's first T-stem (junction 26; tests/test_probe.py): a car
# steering the left and right experts' average, or straight ahead, is nearer one exit's route
# than the other's at 4 m and 8 m past the entry, and reads as that exit; at 12 m it is
# `LOST_M` from both and reads as lost, as it is. The experts read as their exits at every
# window. So no window shorter than this is a default. This project's choice.
WINDOW_AFTER_M = 12.0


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
    labels: list[str] = field(default_factory=list)  # `label` at each frame of the window

    @property
    def label(self) -> str:
        """The label most of the pass's frames carried ("" without a `label`)."""
        counts = Counter(self.labels)
        return counts.most_common(1)[0][0] if counts else ""


class JunctionRecorder:
    """Watches one `rollout` of a vector of cars, route-free or on routes (see the module
    docstring).

    Use `rollout(..., watch=recorder)`; afterwards `frames()` gives the decisive frames (as
    `ProbeFrames`, `exit_kind` holding each frame's pass outcome) and `passes` every pass."""

    def __init__(
        self,
        town: Town,
        config: ProbeConfig,
        settle_m: float = 15.0,
        label: Callable[[object], str] | None = None,
    ) -> None:
        """`label(env)`, when given, names something about each frame of a pass (`d2bc guide`:
        the navigation command then active); a pass carries its most common label."""
        if settle_m < config.before_m:
            raise D2BCError(f"closed-loop probe: settle_m {settle_m} must be at least "
                            f"before_m {config.before_m}")  # fmt: skip
        self.town, self.config, self.label = town, config, label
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
            if self.label is not None:
                current.labels.append(self.label(env))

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


def sides(steer: np.ndarray, references: np.ndarray, band: float) -> np.ndarray:
    """(F, S) steering -> (F, S) the exit (column of `references`) each value chose: its
    mode's band (as in `probe.classify`), or, beyond every mode, the outer exit on that side
    (steering harder left than the left expert still chooses left); -1 between the modes."""
    out = np.full(steer.shape, -1, np.int64)
    for i, (values, r) in enumerate(zip(steer, references, strict=True)):
        kinds = np.array(sorted((k for k in range(3) if np.isfinite(r[k])), key=lambda k: r[k]))
        refs = r[kinds]
        gaps = np.diff(refs)
        seg = np.clip(np.searchsorted(refs, values) - 1, 0, len(refs) - 2)  # refs[seg] .. [seg+1]
        low = values <= refs[seg] + band * gaps[seg]
        high = values >= refs[seg + 1] - band * gaps[seg]
        out[i] = np.where(low, kinds[seg], np.where(high, kinds[seg + 1], -1))
    return out


def side_shares(chosen: np.ndarray) -> np.ndarray:
    """(F, S) `sides` -> (F, 5) shares in CATEGORIES' layout: each exit, between, 0 beyond."""
    shares = np.zeros((len(chosen), len(CATEGORIES)))
    for k in range(MODE_COLUMNS):
        shares[:, k] = (chosen == k).mean(1)
    shares[:, CATEGORIES.index("averaging")] = (chosen < 0).mean(1)
    return shares


def split(shares: np.ndarray) -> np.ndarray:
    """(F,) the share of a frame's exit-choosing samples not on its majority exit: 0 when
    every sample chooses one exit, 0.5 for an even split between two."""
    chosen = shares[:, :MODE_COLUMNS]
    total = chosen.sum(1)
    return np.where(total > 0, 1 - chosen.max(1) / np.maximum(total, 1e-12), 0.0)


def switches(chosen: np.ndarray) -> int:
    """Changes from one exit to another along a pass (`sides` of the executed steering;
    frames between the modes skipped)."""
    picked = [c for c in chosen if c >= 0]
    return sum(a != b for a, b in itertools.pairwise(picked))


@dataclass
class ClosedLoopResult:
    """What the samples and the executed steering did on one checkpoint's decisive frames."""

    frames: ProbeFrames
    pass_of: np.ndarray  # (F,) index into the recorder's passes
    executed: np.ndarray  # (F,) the exit the executed steering chose (-1: between)
    beyond: np.ndarray  # (F,) the executed steering lay beyond every mode
    shares: np.ndarray  # (F, 5) the samples' `side_shares`
    seconds: float  # spent drawing the samples

    def profile(self, bins: np.ndarray) -> np.ndarray:
        """(len(bins) - 1, 5) the samples' shares on T-stem frames by metres past the entry."""
        return along_profile(ProbeResult(self.frames.town, self.shares, self.frames, 0.0), bins)


def measure(recorder: JunctionRecorder, steerer) -> ClosedLoopResult:
    """Classify the samples of `steerer` (a `probe.Steerer`) and the executed steering on the
    recorder's decisive frames."""
    frames, executed, pass_of = recorder.frames()
    band = recorder.config.band
    start = time.perf_counter()
    steer = np.asarray(steerer(frames), np.float64) if len(frames) else np.zeros((0, 1))
    seconds = time.perf_counter() - start
    outside = CATEGORIES.index("outside")
    beyond = classify(executed[:, None], frames.references, band)[:, outside] > 0.5
    return ClosedLoopResult(
        frames,
        pass_of,
        sides(executed[:, None], frames.references, band)[:, 0],
        beyond,
        side_shares(sides(steer, frames.references, band)),
        seconds,
    )


def pass_rows(recorder: JunctionRecorder, result: ClosedLoopResult) -> list[dict]:
    """One row per pass with decisive frames: approach, outcome, frames, the executed
    steering's exits and switches, the samples' share between the exits and their split."""
    rows = []
    splits = split(result.shares)
    between = CATEGORIES.index("averaging")
    for p in np.unique(result.pass_of):
        mine = result.pass_of == p
        the_pass = recorder.passes[int(p)]
        approach = recorder.approaches[the_pass.approach]
        row = {"pass": int(p), "env": the_pass.env, "approach": approach.name,
               "label": the_pass.label,
               "t_stem": approach.t_stem, "outcome": the_pass.outcome, "frames": int(mine.sum())}  # fmt: skip
        for k, kind in enumerate(KINDS):
            row[f"executed_{kind}"] = round(float(np.mean(result.executed[mine] == k)), 4)
        row["executed_between"] = round(float(np.mean(result.executed[mine] < 0)), 4)
        row["executed_beyond"] = round(float(np.mean(result.beyond[mine])), 4)
        row["switches"] = switches(result.executed[mine])
        row["samples_between"] = round(float(result.shares[mine, between].mean()), 4)
        row["samples_split"] = round(float(splits[mine].mean()), 4)
        rows.append(row)
    return rows


def summary(rows: list[dict], t_stems_only: bool = False, seed: int = 0) -> dict:
    """Passes pooled: how many, how they ended, and the pass rows' measures averaged over
    passes (95% bootstrap intervals over passes for the samples' split and the switches)."""
    chosen = [r for r in rows if r["t_stem"] or not t_stems_only]
    out: dict = {"passes": len(chosen), "frames": sum(r["frames"] for r in chosen)}
    if not chosen:
        return out
    out["distinct_approaches"] = len({r["approach"] for r in chosen})
    out["ended_in_window"] = sum(r["outcome"].startswith("ended") for r in chosen)
    for name in ("executed_between", "executed_beyond", "samples_between"):
        out[name] = round(float(np.mean([r[name] for r in chosen])), 4)
    for name in ("samples_split", "switches"):
        values = np.array([r[name] for r in chosen], np.float64)
        lo, hi = bootstrap_ci(values, seed, 1000)
        out.update({name: round(float(values.mean()), 4), f"{name}_ci_low": round(lo, 4),
                    f"{name}_ci_high": round(hi, 4)})  # fmt: skip
    out["passes_with_a_switch"] = sum(r["switches"] > 0 for r in chosen)
    return out


def outcome_rows(rows: list[dict]) -> list[dict]:
    """Pass rows grouped by checkpoint, town, T-stem or not, label and outcome: how many passes
    and their mean executed exits, between and beyond shares, samples between, switches."""
    keys = ("method", "run", "epoch", "town")
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        group = (*(r[k] for k in keys), is_t_stem(r), r.get("label", ""), r["outcome"])
        groups.setdefault(group, []).append(r)
    out = []
    for (*who, t_stem, label, outcome), mine in groups.items():
        row = {**dict(zip(keys, who, strict=True)), "t_stem": t_stem, "label": label,
               "outcome": outcome, "passes": len(mine)}  # fmt: skip
        for name in (*(f"executed_{k}" for k in KINDS), "executed_between", "executed_beyond",
                     "samples_between", "switches"):  # fmt: skip
            row[name] = round(float(np.mean([float(r[name]) for r in mine])), 3)
        out.append(row)
    return out


def coverage_rows(rows: list[dict]) -> list[dict]:
    """T-stem passes grouped by checkpoint, town and how its training demonstrations took that
    stem (`junctions.stem_demonstrated`; passes where that is not known are left out): how
    many passes went left, went right, were lost, or ended inside the pass."""
    keys = ("method", "run", "epoch", "town")
    out = []
    for who, demonstrated, passes in by_stem_coverage(rows, keys):
        outcomes = [p["outcome"] for p in passes]
        out.append({**dict(zip(keys, who, strict=True)), "demonstrated": demonstrated,
                    "passes": len(outcomes), "left": outcomes.count("left"),
                    "right": outcomes.count("right"), "lost": outcomes.count("lost"),
                    "ended": sum(o.startswith("ended") for o in outcomes)})  # fmt: skip
    return out
