"""Junctions, dataset coverage and the junction probe, validated on known policies."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from conftest import driving_data_or_skip
from d2bc.envs.driving.demonstrations import route_free_routes
from d2bc.envs.driving.env import load_town
from d2bc.envs.driving.junctions import (
    by_stem_coverage,
    junction_approaches,
    junction_coverage,
    starts_in_junction,
    traversals,
)
from d2bc.errors import D2BCError
from d2bc.evaluate.probe import (
    CATEGORIES,
    ProbeConfig,
    classify,
    coverage,
    decisive,
    mean_steerer,
    mixture_steerer,
    mode_shares,
    pooled,
    probe,
    record_frames,
)
from d2bc.policies.observation import ObservationSpec

DATA = driving_data_or_skip()
SPEC = ObservationSpec(4, True, "current", None, (4, 32, 32))
CONFIG = ProbeConfig(samples=32)


@pytest.fixture(scope="module")
def town01():
    return load_town("Town01", DATA)[0]


@pytest.fixture(scope="module")
def frames01():
    return record_frames("Town01", SPEC, CONFIG, DATA)


def test_every_multi_exit_approach_is_found_once(town01):
    approaches = junction_approaches(town01)
    # Town01 has 12 T-junctions: 3 approaches each, 2 ways out of each, one of them a T-stem.
    assert len(approaches) == 36
    assert len({a.name for a in approaches}) == 36
    assert sum(a.t_stem for a in approaches) == 12
    assert Counter(len(a.exits) for a in approaches) == {2: 36}
    for a in approaches:
        assert all(m.entry == a.entry and m.junction == a.junction for m in a.exits)


def test_route_free_demonstrations_never_start_inside_a_junction(town01):
    for seed in (0, 1):
        routes = route_free_routes(town01, seed=seed)
        assert not any(town01.lanes.junction[r.nodes[0]] for r in routes)
        starts = [np.column_stack([r.xy[:1], r.yaw[:1]]) for r in routes]
        assert starts_in_junction(town01, starts) == 0


def test_coverage_counts_the_manoeuvre_each_route_was_built_around(town01):
    routes = route_free_routes(town01, seed=0, count=6)
    paths = [np.column_stack([r.xy, r.yaw]) for r in routes]
    crossed = [traversals(town01, p) for p in paths]
    for route, found in zip(routes, crossed, strict=True):
        kind, junction = route.name.split("-")[2], int(route.name.split("-j")[1])
        assert any(t.kind == kind and t.junction == junction for t in found), route.name
    rows = junction_coverage(town01, paths)
    total = sum(len(found) for found in crossed)
    assert sum(r["demos"] for r in rows) == total
    assert all(r["demos"] == sum(r[f"demos_{k}"] for k in ("left", "right", "straight"))
               for r in rows)  # fmt: skip


def test_classify_bands_and_averaging_by_hand():
    refs = np.array([[-0.6, 0.4, np.nan]])  # left at -0.6, right at 0.4: gap 1.0
    samples = np.array([[-0.6, -0.3, -0.1, 0.3, 0.9, -1.0]])
    shares = classify(samples, refs, band=1 / 3)[0]
    got = dict(zip(CATEGORIES, shares * 6, strict=True))
    # -0.6 and -0.3 in left (-0.6 +- 0.333), 0.3 in right, -0.1 between, 0.9 and -1.0 beyond.
    assert got == pytest.approx({"left": 2, "right": 1, "straight": 0, "averaging": 1,
                                 "outside": 2})  # fmt: skip
    assert decisive(np.array([[0.0, 0.1, np.nan], [0.0, 0.5, np.nan]]), 0.15).tolist() == [
        False,
        True,
    ]


def test_t_stems_group_by_checkpoint_then_by_how_the_data_took_them():
    def row(run, t_stem, left, right):
        return {"run": run, "t_stem": t_stem, "demos_left": left, "demos_right": right}

    rows = [row("b", True, 1, 1), row("a", "True", 0, 0), row("a", True, 2, 0),
            row("a", "False", 3, 3), row("a", True, "", ""), row("b", "1", 0, 4),
            row("b", True, 5, 2)]  # fmt: skip
    got = [(who, demonstrated, len(group)) for who, demonstrated, group in
           by_stem_coverage(rows, ("run",))]  # fmt: skip
    # not a T-stem (CSV "False") and unknown coverage (blank counts) are left out
    assert got == [(("a",), "left only", 1), (("a",), "neither", 1), (("b",), "both ways", 2),
                   (("b",), "right only", 1)]  # fmt: skip


def test_probe_validated_on_a_mixture_of_experts_and_on_their_mean(frames01):
    assert len(frames01) > 100
    assert set(np.unique(frames01.approach)) == set(range(36))  # every approach has frames
    assert frames01.along_m.min() >= -CONFIG.before_m and frames01.along_m.max() <= CONFIG.after_m
    mixture = probe(frames01, mixture_steerer(CONFIG), CONFIG).approach_rows(CONFIG)
    stems = pooled(mixture, CONFIG, t_stems_only=True)
    assert stems["approaches"] == 12
    assert stems["commitment"] == 1.0 and stems["averaging"] == 0.0
    assert stems["left"] == pytest.approx(0.5, abs=0.05)
    assert stems["right"] == pytest.approx(0.5, abs=0.05)
    assert pooled(mixture, CONFIG)["commitment"] == 1.0
    mean = pooled(probe(frames01, mean_steerer(CONFIG), CONFIG).approach_rows(CONFIG), CONFIG)
    assert mean["commitment"] == 0.0 and mean["averaging"] == 1.0
    assert mean["ci_low"] == mean["ci_high"] == 0.0
    # The ambiguous frames (the turn barely begun) lie at T-stems, before or at the entry.
    early = pooled(mixture, CONFIG, t_stems_only=True, frame_set="ambiguous")
    assert early["approaches"] >= 6 and early["commitment"] == 1.0
    stems = np.array([a.t_stem for a in frames01.approaches])[frames01.approach]
    assert frames01.ambiguous.any() and stems[frames01.ambiguous].all()
    assert frames01.along_m[frames01.ambiguous].max() <= 0.5
    # The T-stems apart by how a policy's training data took them (blank: not known, left out)
    from d2bc.evaluate.probe import coverage_rows

    who = {"method": "mixture", "run": "r", "epoch": 1, "town": "Town01"}
    at_stems = [r for r in mixture if r["t_stem"]]
    names = sorted({r["approach"] for r in at_stems})
    demos = {n: {"demos_left": k % 2, "demos_right": 1, "demos_straight": 0}
             for k, n in enumerate(names)}  # fmt: skip
    tagged = [{**who, **r, **demos.get(r["approach"], dict.fromkeys(demos[names[0]], ""))}
              for r in mixture]  # fmt: skip
    found = {(g["demonstrated"], g["frame_set"]): g for g in coverage_rows(tagged, CONFIG)}
    assert {k[0] for k in found} == {"both ways", "right only"}
    assert sum(found[(d, "decisive")]["approaches"] for d in ("both ways", "right only")) == 12
    assert all(g["commitment"] == 1.0 for g in found.values())


# ------------------------------------------------- calibration on noisy known policies
def _ambiguous_stem_references(frames) -> np.ndarray:
    stems = np.array([a.t_stem for a in frames.approaches])[frames.approach]
    return frames.references[frames.ambiguous & stems][:, :2]  # T-stems: left, right


def _noisy(references: np.ndarray, how: str, sd: float, seed: int, samples: int = 64):
    """(F, S) steering of a known policy, blurred by N(0, sd): `mixture` of the two exits
    50/50, their `mean`, one exit (`single`, the left) or `straight` ahead (0)."""
    rng = np.random.default_rng(seed)
    f = len(references)
    if how == "mixture":
        centre = references[np.arange(f)[:, None], rng.integers(2, size=(f, samples))]
    else:
        value = {"mean": references.mean(1), "single": references[:, 0],
                 "straight": np.zeros(f)}[how]  # fmt: skip
        centre = np.repeat(value[:, None], samples, axis=1)
    return centre + rng.normal(0.0, sd, (f, samples))


def _calibration_failures(commitment, references: np.ndarray) -> list[str]:
    """The criteria a commitment measure must meet on the recorded T-stem frames, for every
    noise sd from 0 to half the median gap of the exits' references (where two blurred modes
    just stay apart); returns those it fails."""
    gaps = references[:, 1] - references[:, 0]
    failures = []
    for k, sd in enumerate(np.linspace(0.0, np.median(gaps) / 2, 9)):
        mixture = commitment(_noisy(references, "mixture", sd, k), references)
        mean = commitment(_noisy(references, "mean", sd, 100 + k), references)
        if not mixture > mean:
            failures.append(f"sd {sd:.3f}: mixture {mixture:.3f} not above mean {mean:.3f}")
        if sd <= np.median(gaps) / 4 and not mixture - mean >= 0.5:
            failures.append(f"sd {sd:.3f}: mixture {mixture:.3f}, mean {mean:.3f}: margin < 0.5")
    return failures


def _mode_commitment(steer, references):
    return float(mode_shares(steer, _with_straight(references))[:, :3].sum(1).mean())


def _band_commitment(steer, references):
    return float(classify(steer, _with_straight(references), 1 / 3)[:, :3].sum(1).mean())


def _with_straight(references):  # the probe's (F, 3) layout: left, right, straight (none)
    return np.column_stack([references, np.full(len(references), np.nan)])


def test_commitment_tells_a_noisy_mixture_of_the_exits_from_their_noisy_mean(frames01):
    """On the real ambiguous T-stem frames (the expert's gaps 0.15-0.27), with the probe's
    own classification: the fitted mode shares pass every criterion; the band reading (d2bc
    0.2's commitment) fails them, scoring the noisy mean above the noisy mixture."""
    references = _ambiguous_stem_references(frames01)
    assert len(references) >= 30
    gaps = references[:, 1] - references[:, 0]
    assert gaps.min() > 0.14 and np.median(gaps) < 0.25
    assert _calibration_failures(_mode_commitment, references) == []
    band = _calibration_failures(_band_commitment, references)
    assert any("not above" in f for f in band), band


def test_straight_ahead_is_no_mode_and_one_exit_commits_without_covering(frames01):
    references = _ambiguous_stem_references(frames01)
    full = _with_straight(references)
    assert _mode_commitment(_noisy(references, "straight", 0.0, 0), references) < 0.25
    quarter = np.median(references[:, 1] - references[:, 0]) / 4
    for sd in (0.0, quarter / 2, quarter):
        one = mode_shares(_noisy(references, "single", sd, 1), full)
        both = mode_shares(_noisy(references, "mixture", sd, 2), full)
        straight = _mode_commitment(_noisy(references, "straight", sd, 3), references)
        assert one[:, :3].sum(1).mean() > 0.9 and both[:, :3].sum(1).mean() > 0.9
        assert one[:, 0].mean() > 0.9  # its mass is the left exit's
        assert coverage(one, full).mean() < 0.1 < 0.9 < coverage(both, full).mean()
        assert straight < 0.5


def test_mode_shares_by_hand():
    """Samples on the references commit; samples on their midpoint average; beyond the
    outer exit is outside; a deterministic value within a quarter gap of an exit commits."""
    refs = np.array([[0.0, 0.2, np.nan]] * 4)
    steer = np.array([[0.0] * 5 + [0.2] * 5, [0.1] * 10, [0.4] * 10, [0.04] * 10])
    shares = mode_shares(steer, refs)
    np.testing.assert_allclose(shares[0], [0.5, 0.5, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(shares[1], [0, 0, 0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(shares[2], [0, 0, 0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(shares[3], [1, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(coverage(shares, refs), [1, 0, 0, 0], atol=1e-6)


def test_probe_is_deterministic_and_refuses_a_wrong_steerer(frames01):
    a = probe(frames01, mixture_steerer(CONFIG), CONFIG).approach_rows(CONFIG)
    b = probe(frames01, mixture_steerer(CONFIG), CONFIG).approach_rows(CONFIG)
    assert a == b
    with pytest.raises(D2BCError, match="rows for"):
        probe(frames01, lambda f: np.zeros((3, 2)), CONFIG)
    with pytest.raises(D2BCError, match=r"probe\.band"):
        ProbeConfig(band=0.7)


# --------------------------------------------------------------------- closed loop
def _drive_watched(town, config, drivers, route, label=None):
    """Three cars from the start of `route`, each steered by `drivers[i](state)`, watched."""
    from d2bc.envs.driving.bev import BEVConfig
    from d2bc.envs.driving.env import DrivingConfig
    from d2bc.envs.driving.vector import DrivingVectorEnv
    from d2bc.evaluate.closed_loop import JunctionRecorder
    from d2bc.evaluate.runner import run_episodes

    env_config = DrivingConfig(town="Town01", bev=BEVConfig().scaled(32), horizon=400,
                               data_dir=DATA).for_route_free()  # fmt: skip
    envs = DrivingVectorEnv(len(drivers), env_config)
    recorder = JunctionRecorder(town, config, label=label)

    def decide(obs):
        return np.stack([d(env.state) for d, env in zip(drivers, envs.envs, strict=True)])

    watched = recorder.wrap(decide, envs)
    episodes = run_episodes(watched, envs, [{"route": route}] * len(drivers), SPEC, 400,
                            on_step=recorder.on_step)  # fmt: skip
    recorder.finish([info["ending"] for info in episodes.infos])
    return recorder


def test_closed_loop_probe_follows_the_car_through_its_own_junction_pass(town01):
    """An expert taking the left exit of a T-stem chooses left on every decisive frame and
    never switches; one flipping between the two exits' experts every step switches."""
    from d2bc.envs.driving.expert import PIDExpert
    from d2bc.envs.driving.junctions import extend
    from d2bc.envs.driving.routes import route_from_nodes
    from d2bc.evaluate.closed_loop import measure, outcome_rows, pass_rows, summary

    stem = next(a for a in junction_approaches(town01) if a.t_stem)
    rng = np.random.default_rng(0)
    lead = extend(town01, [stem.entry], 40.0, rng, forward=False)
    routes = {m.kind: route_from_nodes(town01, extend(town01, [*lead, *m.nodes[1:]], 30.0, rng,
                                                      forward=True)) for m in stem.exits}  # fmt: skip
    left, right = PIDExpert(routes["left"].xy), PIDExpert(routes["right"].xy)
    flip_l, flip_r = PIDExpert(routes["left"].xy), PIDExpert(routes["right"].xy)
    turn = iter(range(10**6))

    def flipping(state):
        a, b = flip_l.act(state), flip_r.act(state)
        return a if next(turn) % 2 else b

    recorder = _drive_watched(town01, CONFIG, [left.act, right.act, flipping], routes["left"],
                              label=lambda env: "at" if env.state.speed > 0 else "still")  # fmt: skip
    mixture = measure(recorder, mixture_steerer(CONFIG))
    rows = pass_rows(recorder, mixture)
    at_stem = {r["env"]: r for r in rows if r["approach"] == stem.name}
    assert at_stem[0]["outcome"] == "left" and at_stem[0]["executed_left"] == 1.0
    assert {r["label"] for r in rows} == {"at"}  # each pass carries its frames' label
    assert at_stem[0]["switches"] == 0 and at_stem[0]["frames"] >= 5
    assert at_stem[0]["executed_beyond"] == 0.0 and at_stem[0]["executed_between"] == 0.0
    assert at_stem[1]["outcome"] == "right" and at_stem[1]["executed_right"] == 1.0
    assert at_stem[1]["switches"] == 0
    assert at_stem[2]["switches"] >= 3  # the flipping driver: exits alternate step by step
    stem_summary = summary(rows, t_stems_only=True)
    assert stem_summary["passes_with_a_switch"] >= 1
    assert stem_summary["distinct_approaches"] == 1 and stem_summary["passes"] == 3
    frames = mixture.frames
    assert frames.along_m.min() >= -CONFIG.before_m and frames.along_m.max() <= CONFIG.after_m
    assert set(frames.exit_kind[mixture.pass_of == at_stem[0]["pass"]]) == {"left"}
    # the known committed steerer splits evenly and never lies between; their mean always does
    stems = [r for r in rows if r["t_stem"]]
    assert all(r["samples_between"] == 0.0 for r in rows)
    assert all(0.3 <= r["samples_split"] <= 0.5 for r in stems)
    averaged = pass_rows(recorder, measure(recorder, mean_steerer(CONFIG)))
    assert all(r["samples_between"] == 1.0 and r["samples_split"] == 0.0 for r in averaged)
    # grouped by where the passes went, for the page
    who = {"method": "expert", "run": "r", "epoch": 1, "town": "Town01"}
    grouped = outcome_rows([{**who, **r} for r in rows])
    assert sum(g["passes"] for g in grouped) == len(rows)
    (right_stem,) = [g for g in grouped if g["t_stem"] and g["outcome"] == "right"]
    assert right_stem["passes"] == 1 and right_stem["executed_right"] == 1.0
    # T-stem passes by how the training data took the stem: passes whose coverage is not
    # known (blank) are left out, the others counted by where they went
    from d2bc.evaluate.closed_loop import coverage_rows

    one_way = {"demos_left": 2, "demos_right": 0, "demos_straight": 0}
    unknown = {k: "" for k in one_way}
    (row,) = coverage_rows([{**who, **r, **one_way} for r in rows] +
                           [{**who, **r, **unknown} for r in rows])  # fmt: skip
    assert row["demonstrated"] == "left only" and row["passes"] == len(stems) == 3
    assert (row["left"], row["right"]) == (1 + (at_stem[2]["outcome"] == "left"),
                                           1 + (at_stem[2]["outcome"] == "right"))  # fmt: skip
    both = coverage_rows([{**who, **r, "demos_left": 1, "demos_right": 1, "demos_straight": 0}
                          for r in stems])  # fmt: skip
    assert [r["demonstrated"] for r in both] == ["both ways"]


def test_sides_read_steering_beyond_every_mode_as_the_outer_exit():
    from d2bc.evaluate.closed_loop import side_shares, sides, split

    refs = np.array([[0.1, 0.4, np.nan]])  # left 0.1, right 0.4: bands of 0.1 on each side
    steer = np.array([[-0.5, 0.1, 0.19, 0.25, 0.31, 0.4, 0.9]])
    assert sides(steer, refs, 1 / 3).tolist() == [[0, 0, 0, -1, 1, 1, 1]]
    shares = side_shares(sides(steer, refs, 1 / 3))
    np.testing.assert_allclose(shares[0], [3 / 7, 3 / 7, 0, 1 / 7, 0])
    assert split(shares)[0] == pytest.approx(0.5)
    assert sides(np.array([[-0.7, 0.05]]), np.array([[-0.6, np.nan, 0.0]]), 1 / 3).tolist() == [
        [0, 2]
    ]


def test_closed_loop_reads_known_lost_drivers_as_lost_and_the_experts_never(town01):
    """At Town01's first T-stem (junction 26), from 40 m before it: the left and right
    experts leave by their exits; a car steering their average, and one steering straight
    ahead, end at the stem and read as lost with the default window; at 4 m or 8 m past the
    entry both still read as an exit, which is why no such window is a default."""
    from d2bc.envs.driving.expert import PIDExpert
    from d2bc.envs.driving.junctions import extend
    from d2bc.envs.driving.routes import route_from_nodes
    from d2bc.evaluate.closed_loop import WINDOW_AFTER_M
    from d2bc.experiments.driving import DrivingPreset

    stem = next(a for a in junction_approaches(town01) if a.t_stem)
    assert stem.junction == 26
    rng = np.random.default_rng(0)
    lead = extend(town01, [stem.entry], 40.0, rng, forward=False)
    routes = {m.kind: route_from_nodes(town01, extend(town01, [*lead, *m.nodes[1:]], 30.0, rng,
                                                      forward=True)) for m in stem.exits}  # fmt: skip

    def outcomes(after_m: float) -> list[str]:
        left, right = PIDExpert(routes["left"].xy), PIDExpert(routes["right"].xy)
        avg_l, avg_r, ahead = (PIDExpert(routes[k].xy) for k in ("left", "right", "left"))

        def average(state):
            return 0.5 * (np.asarray(avg_l.act(state)) + np.asarray(avg_r.act(state)))

        def straight(state):
            action = np.array(ahead.act(state), np.float64)
            action[0] = 0.0
            return action

        config = ProbeConfig(samples=4, after_m=after_m)
        recorder = _drive_watched(town01, config, [left.act, right.act, average, straight],
                                  routes["left"])  # fmt: skip
        at = {p.env: p.outcome for p in recorder.passes
              if recorder.approaches[p.approach].name == stem.name}  # fmt: skip
        return [at[i] for i in range(4)]

    preset_default = DrivingPreset.__dataclass_fields__["closed_loop_after_m"].default
    assert preset_default == WINDOW_AFTER_M
    assert outcomes(WINDOW_AFTER_M) == ["left", "right", "lost", "lost"]
    for short in (4.0, 8.0):
        found = outcomes(short)
        assert found[:2] == ["left", "right"]
        assert all(o in ("left", "right") for o in found[2:]), (short, found)
