"""The junction probe: does a driving policy commit to one way at a junction, or average?

Open loop, no rollouts. For every junction approach with more than one kind of exit
(`junctions.junction_approaches`: 36 in Town01, 24 in Town02), the PID expert drives the same
approach once per exit; the frames from `before_m` before the junction entry to `after_m`
inside it are kept, as the policy would stack them. At each kept frame, one expert per exit
(each following its own route from the same recorded poses) says what it would steer there:
these reference steerings define the modes, never the policy.

    frame f, exits e = 1..k sorted by reference steering r_1 < ... < r_k
    decisive     the smallest gap between neighbouring r_e is at least `min_gap`
    commitment   the share of the samples' mass in some exit's mode (`mode_shares`: a mixture
                 of Gaussians centred on the references, their midpoints and beyond the ends,
                 its weights and one shared width fitted to the frame's samples); the rest is
                 averaging (the midpoints) or outside (beyond the ends). 1: a mixture of the
                 experts, noisy or not; 0: their mean, noisy or not
    coverage     how evenly the committed mass splits over the exits (Pielou's evenness:
                 1 an even split, 0 one exit): a one-exit policy commits without covering
    band reading each sample by the band it falls in, r_e - band * gap_left(e) <= steer <=
                 r_e + band * gap_right(e) (`classify`; d2bc 0.2's commitment, kept as
                 `band_commitment`). It cannot tell a noisy mixture from a noisy mean:
                 noise moves the mean's samples into the bands (tests/test_probe.py)

A decisive frame is *ambiguous* when every exit's recording was at nearly the same poses over
its whole frame stack (within `alike_m` = 0.5 m and `alike_deg` = 5 deg, under a pixel at 64 px):
the turn has barely begun, the frame hardly shows which exit is taken, and the choice is the
policy's. Later frames show the turn begun, and even a single-mode policy follows it there.
The expert's steering for the two ways of a T-stem parts slowly (a 0.15 gap only some 3 m
before the junction), so a T-stem has a few ambiguous frames; approaches with a straight exit,
whose recordings part in speed first, have none. Both sets are reported. Each decisive frame gets `samples` steering samples from the policy (its own sampler, one
generator seeded with `seed`; a deterministic policy's one action counts as all of them). A
frame's shares are averaged per approach and pooled over approaches; confidence intervals are
percentile bootstraps over frames (per approach) and over approaches (pooled), since samples of
one frame are not independent.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cache

import numpy as np

from d2bc.envs.driving.bev import BEVConfig
from d2bc.envs.driving.env import DrivingConfig, DrivingEnv, load_town, palette_of
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.junctions import (
    Approach,
    by_stem_coverage,
    extend,
    junction_approaches,
)
from d2bc.envs.driving.routes import route_from_nodes
from d2bc.errors import D2BCError
from d2bc.evaluate.stats import bootstrap_ci
from d2bc.policies.observation import ObservationSpec

CATEGORIES = ("left", "right", "straight", "averaging", "outside")


@dataclass(frozen=True)
class ProbeConfig:
    before_m: float = 8.0  # frames from this far before the junction entry ...
    after_m: float = 4.0  # ... to this far inside it
    settle_m: float = 40.0  # approach driven before the window (the expert settles, stacks fill)
    onward_m: float = 20.0  # route past the exit (the expert's look-ahead needs it)
    frame_every: int = 1  # keep every k-th frame of the window
    samples: int = 64  # policy samples per frame
    min_gap: float = 0.15  # reference steerings this far apart tell the exits apart
    band: float = 1 / 3  # a mode's half-width, as a share of the gap to the next mode
    alike_m: float = 0.5  # recordings this close (and alike_deg) over a stack: ambiguous frame
    alike_deg: float = 5.0
    bootstrap: int = 1000
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("before_m", "after_m", "settle_m", "onward_m", "min_gap"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise D2BCError(f"probe.{name} = {getattr(self, name)!r}: expected >= 0")
        for name in ("frame_every", "samples", "bootstrap"):
            if getattr(self, name) < 1:
                raise D2BCError(f"probe.{name} = {getattr(self, name)!r}: expected >= 1")
        if not 0 < self.band < 0.5:
            raise D2BCError(f"probe.band = {self.band!r}: expected between 0 and 0.5")


@dataclass
class ProbeFrames:
    """The kept frames of one town's approaches, at one policy resolution."""

    town: str
    approaches: list[Approach]
    obs: np.ndarray  # (F, k*C, H, W) uint8, the policy's input
    approach: np.ndarray  # (F,) index into approaches
    exit_kind: np.ndarray  # (F,) the exit the expert drove to in this frame's recording
    along_m: np.ndarray  # (F,) metres past the junction entry (negative: before it)
    references: np.ndarray  # (F, 3) each kind's reference steering (NaN: not an exit here)
    # (F,) the exits' recordings were at nearly the same poses over the frame's stack
    # (`_alike`): the frame hardly shows which exit is being taken; the choice is the policy's.
    ambiguous: np.ndarray

    def __len__(self) -> int:
        return len(self.approach)


def record_frames(
    town_name: str, spec: ObservationSpec, config: ProbeConfig, data_dir: str | None
) -> ProbeFrames:
    """Drive the expert through every approach of the town, once per exit, and keep the
    decisive frames of the window (see the module docstring)."""
    palette = palette_of(spec.env_id)
    recording = replace(config, samples=1)  # the frames do not depend on the policy's samples
    return _record(town_name, spec.frame_stack, spec.grayscale, spec.stack_start, spec.size,
                   palette, recording, data_dir)  # fmt: skip


@cache
def _record(
    town_name, frame_stack, grayscale, stack_start, size, palette, config, data_dir
) -> ProbeFrames:
    spec = ObservationSpec(frame_stack, grayscale, stack_start, None, (0, size, size))
    town, _ = load_town(town_name, data_dir)
    bev = BEVConfig(palette=palette).scaled(size)
    env_config = DrivingConfig(
        town=town_name, bev=bev, horizon=100_000, data_dir=data_dir
    ).for_route_free()
    env = DrivingEnv(env_config)
    approaches = list(junction_approaches(town))
    kinds = ("left", "right", "straight")
    obs, approach_ix, exit_kind, along, refs, ambiguous = [], [], [], [], [], []
    for a_index, approach in enumerate(approaches):
        rng = np.random.default_rng([config.seed, a_index])
        lead = extend(town, [approach.entry], config.settle_m, rng, forward=False)
        routes = {}
        for m in approach.exits:
            nodes = extend(town, [*lead, *m.nodes[1:]], config.onward_m, rng, forward=True)
            routes[m.kind] = route_from_nodes(town, nodes, name=f"{approach.name}-{m.kind}")
        entry_s = {k: float(r.cumulative[r.nodes.index(approach.entry)]) for k, r in routes.items()}
        poses: dict[str, list[tuple[float, float, float]]] = {}
        kept: list[tuple[str, int]] = []  # (exit, step) of this approach's kept frames
        for kind, route in routes.items():
            frame, _ = env.reset(options={"route": route})
            stack = spec.frame_stack_for_rollout()
            stack.reset(frame)
            experts = {k: PIDExpert(r.xy) for k, r in routes.items()}
            poses[kind] = []
            for step in range(100_000):
                poses[kind].append((env.state.x, env.state.y, env.state.yaw))
                actions = {k: e.act(env.state) for k, e in experts.items()}
                s = float(experts[kind].cumulative[experts[kind].progress]) - entry_s[kind]
                if s > config.after_m:
                    break
                if s >= -config.before_m and step % config.frame_every == 0:
                    obs.append(stack.observation())
                    approach_ix.append(a_index)
                    exit_kind.append(kind)
                    along.append(s)
                    refs.append([actions[k][0] if k in actions else np.nan for k in kinds])
                    kept.append((kind, step))
                frame, _, terminated, truncated, info = env.step(actions[kind])
                if info["infraction"] is not None or terminated or truncated:
                    raise D2BCError(
                        f"probe {town_name} {approach.name} ({kind}): the expert ended in "
                        f"{info['ending']} at step {info['steps']}"
                    )
                stack.push(frame)
        ambiguous += [_alike(poses, kind, step, frame_stack, config) for kind, step in kept]
    frames = ProbeFrames(
        town_name,
        approaches,
        np.stack(obs) if obs else np.zeros((0, *spec.shape_chw), np.uint8),
        np.asarray(approach_ix, np.int64),
        np.asarray(exit_kind),
        np.asarray(along, np.float64),
        np.asarray(refs, np.float64).reshape(-1, 3),
        np.asarray(ambiguous, bool),
    )
    keep = decisive(frames.references, config.min_gap)
    return subset(frames, keep)


def _alike(poses: dict, kind: str, step: int, stack: int, config: ProbeConfig) -> bool:
    """Whether every exit's recording was at nearly the same poses over this frame's stack:
    then the frame hardly tells the exits apart, and the policy must choose."""
    mine = np.asarray(poses[kind][max(0, step - stack + 1) : step + 1])
    for other, track in poses.items():
        if other == kind:
            continue
        theirs = np.asarray(track[max(0, step - stack + 1) : step + 1])
        if len(theirs) != len(mine):
            return False
        apart = np.hypot(*(mine[:, :2] - theirs[:, :2]).T).max()
        turned = np.abs(np.angle(np.exp(1j * (mine[:, 2] - theirs[:, 2])))).max()
        if apart > config.alike_m or np.degrees(turned) > config.alike_deg:
            return False
    return True


def subset(frames: ProbeFrames, keep: np.ndarray) -> ProbeFrames:
    return ProbeFrames(
        frames.town,
        frames.approaches,
        frames.obs[keep],
        frames.approach[keep],
        frames.exit_kind[keep],
        frames.along_m[keep],
        frames.references[keep],
        frames.ambiguous[keep],
    )


def decisive(references: np.ndarray, min_gap: float) -> np.ndarray:
    """(F,) whether every pair of neighbouring exits' reference steerings is min_gap apart."""
    keep = np.zeros(len(references), bool)
    for i, r in enumerate(references):
        r = np.sort(r[np.isfinite(r)])
        keep[i] = len(r) >= 2 and float(np.min(np.diff(r))) >= min_gap
    return keep


def classify(steer: np.ndarray, references: np.ndarray, band: float) -> np.ndarray:
    """(F, S) steering values -> (F, 5) shares of CATEGORIES per frame, each value read by the
    band it falls in. Right for one value (the closed-loop probe's executed steering); for a
    frame's samples `mode_shares` is the measure, since noise carries a policy's mass across
    bands and a noisy mean of the exits lands in their bands as often as a noisy mixture."""
    shares = np.zeros((len(steer), len(CATEGORIES)))
    for i, (samples, r) in enumerate(zip(steer, references, strict=True)):
        kinds = [k for k in range(3) if np.isfinite(r[k])]
        order = sorted(kinds, key=lambda k: r[k])
        values = np.array([r[k] for k in order])
        gaps = np.diff(values)
        in_mode = np.zeros(len(samples), bool)
        for j, kind in enumerate(order):
            left = gaps[j - 1] if j > 0 else gaps[0]
            right = gaps[j] if j < len(gaps) else gaps[-1]
            hit = (samples >= values[j] - band * left) & (samples <= values[j] + band * right)
            shares[i, kind] = hit.mean()
            in_mode |= hit
        between = (samples >= values[0]) & (samples <= values[-1]) & ~in_mode
        shares[i, 3] = between.mean()
        shares[i, 4] = 1.0 - in_mode.mean() - shares[i, 3]
    return shares


def mode_centres(references: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) references -> (F, 7) mixture centres and (F, 7) their CATEGORIES index (-1:
    unused). For exits r_1 < ... < r_k with gaps g_j: one centre outside each end (half the
    outer gap beyond), each exit's reference, and the midpoint of each pair of neighbours."""
    centres = np.full((len(references), 7), np.nan)
    labels = np.full((len(references), 7), -1, np.int64)
    out, between = CATEGORIES.index("outside"), CATEGORIES.index("averaging")
    for i, r in enumerate(references):
        order = sorted((k for k in range(3) if np.isfinite(r[k])), key=lambda k: r[k])
        values = r[order]
        gaps = np.diff(values)
        c = [values[0] - gaps[0] / 2]
        lab = [out]
        for j, kind in enumerate(order):
            c.append(values[j])
            lab.append(kind)
            if j < len(gaps):
                c.append(values[j] + gaps[j] / 2)
                lab.append(between)
        c.append(values[-1] + gaps[-1] / 2)
        lab.append(out)
        centres[i, : len(c)], labels[i, : len(lab)] = c, lab
    return centres, labels


def mode_shares(steer: np.ndarray, references: np.ndarray, iterations: int = 200) -> np.ndarray:
    """(F, S) steering samples -> (F, 5) the share of each frame's sample mass in each exit's
    mode, between the modes (averaging) and beyond them (outside), in CATEGORIES' layout.

    The samples are fitted, by maximum likelihood (EM: Dempster, Laird & Rubin 1977), with a
    mixture of Gaussians whose centres are fixed by the expert (`mode_centres`: the exits'
    references, their midpoints and one beyond each end) and share one width; only the
    weights and the width are estimated, so a mode's place comes from the expert, never from
    the policy. This is the mixing-proportion problem with known components (Redner & Walker
    1984, sec. 4): each weight is the share of the mass that component explains. A noisy
    mixture of the exits is explained by the exits' components and a noisy mean by the
    midpoint's, whatever the noise, as long as the data tell the shapes apart (two equal
    modes blurred by an sd of half their gap merge into one flat top). A deterministic
    policy's samples (all equal) sit on their nearest centre: within a quarter gap of an exit
    they commit to it."""
    steer = np.asarray(steer, np.float64)
    centres, labels = mode_centres(references)
    used = labels >= 0
    gaps = np.array([np.min(np.diff(np.sort(r[np.isfinite(r)]))) for r in references])
    floor = 0.01 * gaps[:, None]  # the width never collapses onto one value
    weights = used / used.sum(1, keepdims=True)
    width = np.maximum(steer.std(1, keepdims=True), floor)
    dist2 = (steer[:, :, None] - np.nan_to_num(centres)[:, None, :]) ** 2  # (F, S, 7)
    with np.errstate(divide="ignore"):
        for _ in range(iterations):
            log = np.log(weights)[:, None, :] - 0.5 * dist2 / width[:, :, None] ** 2
            log = np.where(used[:, None, :], log, -np.inf)
            log -= log.max(2, keepdims=True)
            resp = np.exp(log)
            resp /= resp.sum(2, keepdims=True)
            weights = resp.mean(1)
            width = np.sqrt((resp * dist2).sum((1, 2)) / steer.shape[1])[:, None]
            width = np.maximum(width, floor)
    shares = np.zeros((len(steer), len(CATEGORIES)))
    for c in range(len(CATEGORIES)):
        shares[:, c] = np.where(labels == c, weights, 0.0).sum(1)
    return shares


def coverage(shares: np.ndarray, references: np.ndarray) -> np.ndarray:
    """(F, 5) shares -> (F,) how evenly the committed mass splits over the frame's exits:
    Pielou's evenness (1966), the Shannon entropy of the exits' shares over its maximum,
    log k. 1: every exit equally; 0: one exit only (or no mass in any mode)."""
    exits = shares[:, : CATEGORIES.index("averaging")]
    k = np.isfinite(references).sum(1)
    total = exits.sum(1, keepdims=True)
    p = np.where(total > 1e-9, exits / np.maximum(total, 1e-12), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        entropy = -np.where(p > 0, p * np.log(p), 0.0).sum(1)
    return np.where((total[:, 0] > 1e-9) & (k > 1), entropy / np.log(np.maximum(k, 2)), 0.0)


Steerer = Callable[[ProbeFrames], np.ndarray]  # frames -> (F, S) steering samples


def policy_steerer(policy, config: ProbeConfig, batch_frames: int = 8) -> Steerer:
    """A saved policy as a Steerer: `config.samples` samples per frame with its own sampler,
    from one generator seeded with `config.seed`, `batch_frames` frames per call."""
    import torch

    def steer(frames: ProbeFrames) -> np.ndarray:
        generator = torch.Generator(device=policy.device).manual_seed(config.seed)
        samples = 1 if policy.deterministic else config.samples
        out = []
        for start in range(0, len(frames), batch_frames):
            obs = torch.from_numpy(frames.obs[start : start + batch_frames])
            actions = policy.act(obs, samples, generator)[..., 0].cpu().numpy()
            out.append(np.repeat(actions, config.samples // samples, axis=1))
        return np.concatenate(out) if out else np.zeros((0, config.samples))

    return steer


def mixture_steerer(config: ProbeConfig) -> Steerer:
    """The known committed policy: each sample is one exit's reference, chosen uniformly."""

    def steer(frames: ProbeFrames) -> np.ndarray:
        rng = np.random.default_rng(config.seed)
        out = np.empty((len(frames), config.samples))
        for i, r in enumerate(frames.references):
            options = r[np.isfinite(r)]
            out[i] = options[rng.integers(len(options), size=config.samples)]
        return out

    return steer


def mean_steerer(config: ProbeConfig) -> Steerer:
    """The known averaging policy: the mean of the exits' references, every sample."""

    def steer(frames: ProbeFrames) -> np.ndarray:
        mean = np.nanmean(frames.references, axis=1)
        return np.repeat(mean[:, None], config.samples, axis=1)

    return steer


@dataclass
class ProbeResult:
    town: str
    shares: np.ndarray  # (F, 5) per frame: `mode_shares` of the samples
    frames: ProbeFrames
    seconds: float  # spent in the steerer
    band_shares: np.ndarray | None = None  # (F, 5) `classify`: the 0.2 probe's band reading

    @property
    def coverage(self) -> np.ndarray:
        """(F,) `coverage` of each frame's mode shares."""
        return coverage(self.shares, self.frames.references)

    def approach_rows(self, config: ProbeConfig) -> list[dict]:
        """One row per approach and frame set (every decisive frame; the ambiguous ones alone):
        mean shares over its frames, commitment with its 95% CI, coverage, and the band
        reading's commitment (`band_commitment`, the measure of d2bc 0.2's pages)."""
        rows = []
        spread = self.coverage
        bands = self.band_shares if self.band_shares is not None else self.shares
        sets = (("decisive", np.ones(len(self.frames), bool)), ("ambiguous", self.frames.ambiguous))
        for (frame_set, chosen), (a_index, approach) in itertools.product(
            sets, enumerate(self.frames.approaches)
        ):
            mine = (self.frames.approach == a_index) & chosen
            if not mine.any():
                continue
            shares = self.shares[mine]
            committed = shares[:, :3].sum(1)
            lo, hi = _bootstrap(committed, config.seed + a_index, config.bootstrap)
            row = {
                "town": self.town,
                "approach": approach.name,
                "junction": approach.junction,
                "exits": "/".join(approach.kinds),
                "t_stem": approach.t_stem,
                "frame_set": frame_set,
                "frames": int(mine.sum()),
            }
            row.update(
                {c: round(float(v), 4) for c, v in zip(CATEGORIES, shares.mean(0), strict=True)}
            )
            row.update(commitment=round(float(committed.mean()), 4), ci_low=lo, ci_high=hi)
            row.update(coverage=round(float(spread[mine].mean()), 4),
                       band_commitment=round(float(bands[mine, :3].sum(1).mean()), 4))  # fmt: skip
            rows.append(row)
        return rows


def pooled(
    rows: list[dict], config: ProbeConfig, t_stems_only: bool = False, frame_set: str = "decisive"
) -> dict:
    """Shares and commitment averaged over approaches, 95% CI by bootstrap over approaches."""
    chosen = [r for r in rows if (r["t_stem"] or not t_stems_only) and r["frame_set"] == frame_set]
    if not chosen:
        nan = float("nan")
        return {"approaches": 0, "frames": 0, **dict.fromkeys(CATEGORIES, nan),
                "commitment": nan, "ci_low": nan, "ci_high": nan, "coverage": nan,
                "band_commitment": nan}  # fmt: skip
    committed = np.array([r["commitment"] for r in chosen])
    lo, hi = _bootstrap(committed, config.seed, config.bootstrap)
    out = {"approaches": len(chosen), "frames": sum(r["frames"] for r in chosen)}
    out.update({c: round(float(np.mean([r[c] for r in chosen])), 4) for c in CATEGORIES})
    out.update(commitment=round(float(committed.mean()), 4), ci_low=lo, ci_high=hi)
    for name in ("coverage", "band_commitment"):  # absent from the rows of d2bc 0.2's parts
        if all(name in r and r[name] not in ("", None) for r in chosen):
            out[name] = round(float(np.mean([float(r[name]) for r in chosen])), 4)
    return out


def coverage_rows(rows: list[dict], config: ProbeConfig) -> list[dict]:
    """T-stem approaches pooled (`pooled`) per checkpoint, town and frame set, apart by how the
    checkpoint's training demonstrations took each stem (`junctions.stem_demonstrated`; rows
    where that is not known are left out): are a policy's modes there only where its data
    showed them?"""
    keys = ("method", "run", "epoch", "town")
    out = []
    for who, demonstrated, approaches in by_stem_coverage(rows, keys):
        for frame_set in ("ambiguous", "decisive"):
            found = pooled(approaches, config, True, frame_set)
            if found["approaches"]:
                out.append({**dict(zip(keys, who, strict=True)), "demonstrated": demonstrated,
                            "frame_set": frame_set, **found})  # fmt: skip
    return out


def _bootstrap(values: np.ndarray, seed: int, draws: int) -> tuple[float, float]:
    lo, hi = bootstrap_ci(values, seed, draws)
    return round(lo, 4), round(hi, 4)


def probe(frames: ProbeFrames, steerer: Steerer, config: ProbeConfig) -> ProbeResult:
    """Classify a steerer's samples at every kept frame."""
    if not len(frames):
        raise D2BCError(f"probe {frames.town}: no decisive frame at any junction approach")
    start = time.perf_counter()
    steer = np.asarray(steerer(frames), np.float64)
    seconds = time.perf_counter() - start
    if steer.shape[0] != len(frames):
        raise D2BCError(f"probe: the steerer gave {steer.shape[0]} rows for {len(frames)} frames")
    return ProbeResult(
        frames.town,
        mode_shares(steer, frames.references),
        frames,
        seconds,
        classify(steer, frames.references, config.band),
    )


def along_profile(result: ProbeResult, bins: np.ndarray, t_stems_only: bool = True) -> np.ndarray:
    """(len(bins) - 1, 5) mean shares per distance bin (metres past the entry), for the figure."""
    stems = np.array([a.t_stem for a in result.frames.approaches])[result.frames.approach]
    keep = stems if t_stems_only else np.ones(len(stems), bool)
    where = np.digitize(result.frames.along_m, bins) - 1
    out = np.full((len(bins) - 1, len(CATEGORIES)), np.nan)
    for b in range(len(bins) - 1):
        mask = keep & (where == b)
        if mask.any():
            out[b] = result.shares[mask].mean(0)
    return out


__all__ = [
    "CATEGORIES",
    "ProbeConfig",
    "ProbeFrames",
    "ProbeResult",
    "classify",
    "coverage",
    "decisive",
    "mean_steerer",
    "mixture_steerer",
    "mode_centres",
    "mode_shares",
    "policy_steerer",
    "pooled",
    "probe",
    "record_frames",
]
