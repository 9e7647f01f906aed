"""Recovery demonstrations, and the route-conditioned evaluation that tells failures apart."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import find_driving_data
from d2bc.envs.driving.demonstrations import (
    Recovery,
    collect_driving,
    demonstration_config,
    training_route,
)
from d2bc.envs.driving.noiser import INFRACTION_MARGIN_STEPS, ActionNoiser
from d2bc.errors import D2BCError

_FOUND, _REASON = find_driving_data()
needs_maps = pytest.mark.skipif(_FOUND is None, reason=_REASON)
DATA = str(_FOUND)


# ------------------------------------------------------------------ the noisers
@pytest.mark.parametrize("name", ["d2bc", "cil"])
def test_a_noiser_is_seeded_on_simulation_time(name):
    def offsets(seed):
        noiser = ActionNoiser(name, seed)
        return np.array([noiser.offset(6.0) for _ in range(600)])

    a, b, c = offsets(3), offsets(3), offsets(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert (np.abs(a[:, 0]) > 0).mean() > 0.1  # it perturbs the steering a good share of steps


def test_the_d2bc_setting_is_square_steering_pulses_within_its_bounds():
    noiser = ActionNoiser("d2bc", 0)
    steer = np.array([noiser.offset(6.0) for _ in range(3000)])
    assert np.all(steer[:, 1] == 0)  # throttle untouched
    on = steer[:, 0][steer[:, 0] != 0]
    assert np.all((np.abs(on) >= 0.15) & (np.abs(on) <= 0.3))
    assert (on > 0).any() and (on < 0).any()  # both signs
    edges = np.flatnonzero(np.diff((steer[:, 0] != 0).astype(int)) == 1)
    gaps = np.diff(edges) * 0.1  # seconds between pulse starts
    assert gaps.min() >= 2.0 - 1e-6 and gaps.max() <= 4.0 + 0.1


def test_the_cil_setting_ramps_and_scales_with_speed():
    slow, fast = ActionNoiser("cil", 1), ActionNoiser("cil", 1)
    a = np.array([slow.offset(0.0) for _ in range(1200)])
    b = np.array([fast.offset(10.0) for _ in range(1200)])
    # the same pulses (same seed), steering scaled by 25 / (2.3 speed + 5): 5 at rest, 0.89 at 10
    np.testing.assert_allclose(a[:, 0] / 5.0, b[:, 0] / (25 / 28.0), atol=1e-6)
    np.testing.assert_array_equal(a[:, 1], b[:, 1])  # throttle is not speed-scaled
    assert np.abs(a[:, 0] / 5.0).max() <= 0.55 + 1e-6
    steps = np.abs(np.diff(a[:, 1]))
    # ramps at 0.03 x intensity per second (intensity 10 + U{-2..2}, 0.1 s steps); CIL's own
    # jumps (to two thirds of the peak when the ramp down begins, to 0 when it ends) are rare
    assert 0.024 - 1e-6 <= np.median(steps[steps > 0]) <= 0.036 + 1e-6


def test_an_unknown_noise_is_refused_by_name():
    with pytest.raises(D2BCError, match=r"noise 'gauss'.*d2bc"):
        ActionNoiser("gauss", 0)


# ------------------------------------------------------------------ collection
def _route_zero():
    """Leaderboard Town01 route 0 (the recovery presets') and its 32 px recording env."""
    from d2bc.envs.driving.env import load_town

    town, _ = load_town("Town01", DATA)
    return training_route(town, DATA, 0), demonstration_config("Town01", 32, True, DATA)


@needs_maps
def test_labels_are_the_clean_expert_at_the_executed_state(tmp_path):
    """Replaying the executed actions from the start reproduces every stored state, and a
    fresh expert fed those states gives back every stored label exactly; the executed action
    is the label plus the noiser's pulse (clipped), and the same seed gives the same store."""
    from d2bc.data.store import EpisodeStore
    from d2bc.envs.driving.env import DrivingEnv
    from d2bc.envs.driving.expert import PIDExpert

    route, config = _route_zero()
    recovery = Recovery("d2bc", 1)
    store = collect_driving(tmp_path / "a.zarr", [route], config, 300, {}, False, recovery, 5)
    assert store.num_episodes == 2 and store.metadata["routes"][1].endswith("+d2bc-1")
    ends = store.episode_ends
    label, executed = store.read("action"), store.read("executed")
    pose, obs = store.read("pose"), store.read("obs")
    np.testing.assert_array_equal(label[: ends[0]], executed[: ends[0]])  # the clean episode
    lo, hi = ends[0], ends[1]
    env, expert = DrivingEnv(config), PIDExpert(route.xy)
    noiser = ActionNoiser("d2bc", [5, 1])
    frame, _ = env.reset(options={"route": route})
    for t in range(lo, hi):
        np.testing.assert_array_equal(frame, obs[t])
        np.testing.assert_allclose(pose[t], [env.state.x, env.state.y, env.state.yaw], atol=1e-5)
        np.testing.assert_array_equal(expert.act(env.state), label[t])
        pulse = noiser.offset(env.state.speed)
        np.testing.assert_allclose(executed[t], np.clip(label[t] + pulse, [-1, 0], [1, 1]),
                                   atol=1e-6)  # fmt: skip
        frame, *_ = env.step(executed[t])
    differs = np.abs(executed[lo:hi, 0] - label[lo:hi, 0]) > 1e-6
    assert 0.1 < differs.mean() < 0.5
    again = collect_driving(tmp_path / "b.zarr", [route], config, 300, {}, False, recovery, 5)
    other = collect_driving(tmp_path / "c.zarr", [route], config, 300, {}, False, recovery, 6)
    for name in ("obs", "action", "executed", "pose"):
        np.testing.assert_array_equal(store.read(name), again.read(name))
    assert not np.array_equal(store.read("executed"), other.read("executed"))
    # a store of clean demonstrations is not extended with recovery ones
    collect_driving(tmp_path / "d.zarr", [route], config, 50, {}, False)
    with pytest.raises(D2BCError, match="clean demonstrations"):
        collect_driving(tmp_path / "d.zarr", [route], config, 50, {}, False, recovery, 5)
    assert EpisodeStore.open(tmp_path / "d.zarr").num_episodes == 1


@needs_maps
def test_a_perturbed_episode_ending_in_an_infraction_is_kept_up_to_a_margin(tmp_path):
    """A noise far stronger than either setting drives the car off the road: the episode is
    kept up to INFRACTION_MARGIN_STEPS before the infraction and the store says so."""
    from d2bc.envs.driving import noiser

    route, config = _route_zero()
    strong = (noiser.SquarePulses(offset=(0.9, 1.0), hold_s=(3.0, 3.0), every_s=(2.0, 2.0)),)
    noiser.SETTINGS["d2bc"], kept = strong, noiser.SETTINGS["d2bc"]
    try:
        store = collect_driving(tmp_path / "s.zarr", [route], config, 600, {}, False,
                                Recovery("d2bc", 1), 0)  # fmt: skip
    finally:
        noiser.SETTINGS["d2bc"] = kept
    cut = store.metadata["recovery_truncated"]["1"]
    length = int(store.episode_ends[1] - store.episode_ends[0])
    assert length == cut["step"] - INFRACTION_MARGIN_STEPS
    assert cut["infraction"] in ("outside_lane", "wrong_lane", "collision", "route_deviation")


# ------------------------------------------------------------------ routes and where it ended
@needs_maps
def test_training_route_manoeuvres_match_the_diagnosis():
    """Route 7 (the paper presets') turns only right; route 0 (the recovery presets') turns
    both ways."""
    from d2bc.envs.driving.env import load_town
    from d2bc.envs.driving.manoeuvres import route_manoeuvres
    from d2bc.envs.driving.routes import leaderboard_routes

    town, _ = load_town("Town01", DATA)
    routes = leaderboard_routes(town, data_dir=DATA)
    seven, zero = route_manoeuvres(town, routes[7], 1100), route_manoeuvres(town, routes[0], 1100)
    assert seven["left turn"] == 0 and seven["left curve"] == 0 and seven["right turn"] == 5
    assert zero["left turn"] == 2 and zero["right turn"] >= 4


@needs_maps
def test_ended_at_names_the_place_along_the_route():
    from d2bc.envs.driving.env import load_town
    from d2bc.envs.driving.manoeuvres import ended_at, segments
    from d2bc.envs.driving.routes import leaderboard_routes

    town, _ = load_town("Town01", DATA)
    route = leaderboard_routes(town, data_dir=DATA)[0]
    parts = segments(town, route)
    left = next(g for g in parts if g.kind == "left turn")
    right = next(g for g in parts if g.kind == "right turn")
    mid = (left.start_m + left.end_m) / 2
    assert ended_at(town, route, mid, 5.0) == "near start"
    assert ended_at(town, route, mid, 100.0) == "left turn"
    assert ended_at(town, route, right.start_m - 5.0, 300.0) == "right turn"  # turning in
    between = (left.end_m + right.start_m) / 2  # route 0's first straight: 40 m to 264 m
    assert ended_at(town, route, between, 150.0) == "straight road"


@needs_maps
def test_evaluation_routes_can_keep_their_start_clear_of_junctions():
    from d2bc.envs.driving.env import load_town
    from d2bc.experiments.driving import evaluation_routes, start_clearance

    town, _ = load_town("Town01", DATA)
    seven = training_route(town, DATA)
    plain = evaluation_routes("Town01", 10, 3000, 10, DATA, seven)
    clear = evaluation_routes("Town01", 10, 3000, 10, DATA, seven, clear_m=30.0)
    assert min(start_clearance(town, r) for r in plain) < 30.0  # seed 10 has such a start
    assert min(start_clearance(town, r) for r in clear) >= 30.0
    again = evaluation_routes("Town01", 10, 3000, 10, DATA, seven, 0.0)
    assert [r.nodes for r in plain] == [r.nodes for r in again]


# ------------------------------------------------------------------ both termination rules
class _Drifting:
    """Steers a little right for ever: leaves its lane after a while, then the road."""

    deterministic = True

    def __init__(self):
        import torch

        self.device = torch.device("cpu")

    def act(self, obs, num_samples, generator):
        import torch

        return torch.tensor([0.04, 0.5]).repeat(len(obs), num_samples, 1)


@needs_maps
def test_the_paper_rule_recorded_under_the_authors_rule_is_the_paper_rollout():
    """Driven under the authors' termination, each rollout records where the paper's rule
    would have ended it; driving the same policy under the paper's rule ends it there."""
    from d2bc.envs.driving import DrivingConfig
    from d2bc.envs.driving.bev import BEVConfig
    from d2bc.envs.driving.env import load_town
    from d2bc.evaluate.rollouts import rollout
    from d2bc.policies.observation import ObservationSpec

    town, _ = load_town("Town01", DATA)
    route = training_route(town, DATA, 0)
    base = DrivingConfig(data_dir=DATA, horizon=400, bev=BEVConfig().scaled(32))
    spec = ObservationSpec(1, True, "current", None, (1, 32, 32))
    authors, _ = rollout(_Drifting(), base.with_testbed("carla", "authors"), [{"route": route}],
                         spec, seed=0)  # fmt: skip
    paper, _ = rollout(_Drifting(), base.with_testbed("carla", "paper"), [{"route": route}],
                       spec, seed=0)  # fmt: skip
    a, p = authors[0], paper[0]
    assert p.infraction is not None and a.steps > p.steps  # the paper's rule ends it earlier
    assert (a.paper_ending, a.paper_distance) == (p.ending, p.distance)
    assert a.paper_completion == pytest.approx(p.completion)
    assert a.paper_route_completion == pytest.approx(p.route_completion)
    assert a.paper_ended_at == p.ended_at and p.paper_ended_at == p.ended_at
    np.testing.assert_array_equal(a.trajectory[: p.steps + 1], p.trajectory)


# ------------------------------------------------------------------ the presets
def test_paper_presets_keep_the_papers_demonstrations_and_evaluation():
    from d2bc.envs.driving.demonstrations import TRAINING_ROUTE
    from d2bc.experiments.carla_free import PRESETS as FREE
    from d2bc.experiments.carla_route import PRESETS as ROUTE

    for name in ("paper", "medium", "quick", "study-pilot"):
        p = ROUTE[name]
        assert (p.training_route, p.recovery, p.eval_start_clear_m, p.own_route) == (
            TRAINING_ROUTE, None, 0.0, False)  # fmt: skip
        assert TRAINING_ROUTE == 7
    for name, p in FREE.items():  # only the presets named for it record recovery data
        assert (p.recovery is None) == ("recovery" not in name), name
    for name in ("recovery-quick", "recovery-pilot"):
        p = ROUTE[name]
        assert p.recovery is not None and p.training_route == 0 and p.terminations == ("authors",)


def test_a_preset_with_a_bad_start_clearance_is_refused():
    from d2bc.experiments.carla_route import PRESETS

    with pytest.raises(D2BCError, match="eval_start_clear_m -1"):
        replace(PRESETS["recovery-quick"], eval_start_clear_m=-1.0)


# ------------------------------------------------------------------ the report's tables
def _row(method, epoch, completion, paper_completion, ending, place, paper_place, **extra):
    return {"group": "sweep", "method": method, "run": f"{method}-0", "epoch": epoch,
            "town": "Town01", "distance_m": 1000 * completion, "completion": completion,
            "route_completion": completion / 2, "ending": ending, "infraction": "",
            "steps": int(3000 * completion), "outside_lane_steps": 0, "wrong_lane_steps": 0,
            "termination": "authors", "paper_ending": "outside_lane" if paper_completion < 1
            else ending, "paper_completion": paper_completion,
            "paper_route_completion": paper_completion / 2,
            "paper_distance_m": 1000 * paper_completion, "ended_at": place,
            "paper_ended_at": paper_place, **extra}  # fmt: skip


def test_table_5_prints_both_rules_from_one_set_of_rollouts():
    from d2bc.report.route import ended_table, own_route_table, route_table

    rows = [
        _row("MSE-BC", 5, 1.0, 0.2, "horizon", "", "left turn"),
        _row("MSE-BC", 5, 0.4, 0.3, "route_deviation", "left curve", "left curve"),
        _row("MSE-BC", 10, 0.5, 0.1, "route_deviation", "straight road", "near start"),
        _row("MSE-BC", 10, 0.5, 0.5, "blocked", "near start", "near start"),
    ]
    text, picked = route_table(rows)
    assert picked == [{"method": "MSE-BC", "epoch": 5}]  # mean completion 0.7 against 0.5
    header, _, line = text.splitlines()[:3]
    cells = dict(zip([c.strip() for c in header.split("|")], [c.strip() for c in line.split("|")],
                     strict=True))  # fmt: skip
    assert cells["completion (authors)"] == "0.70 ± 0.42"  # sample SD of 1.0 and 0.4
    assert cells["paper rule: completion"] == "0.25 ± 0.07"
    assert cells["route completion"] == "0.35 ± 0.21"
    assert cells["paper rule: first epoch all complete"] == "never"
    ended = ended_table(rows)
    assert "| MSE-BC | epoch 5 | 2 | 1 | 0 | 0 | 0 | 0 | 0 | 1 | 0 |" in ended
    paper = ended_table(rows, paper=True)
    assert "| MSE-BC | every checkpoint | 4 | 0 | 2 | 0 | 1 | 0 | 0 | 1 | 0 |" in paper
    own = [{**r, "group": "own-route"} for r in rows[:2]]
    assert "| MSE-BC | Table 5 epoch 5 | 2 |" in own_route_table(own, picked)


def test_rows_of_the_paper_variant_need_no_paper_columns():
    """Old rows (no paper_* columns) ran under the paper variant: Table 5 prints one rule."""
    from d2bc.compat import paper_value
    from d2bc.report.route import has_paper_columns, route_table

    rows = [{k: v for k, v in _row("MSE-BC", 5, 0.4, 0.4, "collision", "", "").items()
             if not k.startswith("paper_")} | {"termination": "paper"}]  # fmt: skip
    assert not has_paper_columns(rows)
    assert paper_value(rows[0], "paper_completion") == 0.4
    assert "paper rule" not in route_table(rows)[0]
    assert paper_value({**rows[0], "termination": "authors"}, "paper_completion") is None


@needs_maps
def test_reproduce_until_collect_stops_after_the_data(tmp_path, capsys):
    """`--until collect` writes the store (with its offsets page) and trains nothing."""
    from d2bc.cli import main

    out = tmp_path / "rq"
    code = main(["reproduce", "carla-route", "--preset", "recovery-quick", "--seed", "3",
                 "--out", str(out), "--data-dir", DATA, "--until", "collect", "--no-progress"])  # fmt: skip
    assert code == 0
    assert "stopped after collect" in capsys.readouterr().out
    assert (out / "data" / "train.zarr").is_dir() and (out / "data" / "offsets.csv").is_file()
    assert not (out / "runs").exists()
    lines = (out / "data" / "offsets.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in lines[1:]] == ["clean", "perturbed"]
