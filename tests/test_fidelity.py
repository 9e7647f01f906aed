"""Driving fidelity: Roach's infraction criteria at their boundaries, CARLA's steering response,
the paper's frame-stack start and batch-independent rollouts."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import find_driving_data
from d2bc.data.dataset import StackedFrameDataset
from d2bc.data.frames import FrameStack, stack_indices
from d2bc.envs.driving import DrivingConfig, DrivingEnv, InfractionConfig
from d2bc.envs.driving.env import load_town
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.infractions import InfractionMonitor, RouteLateral
from d2bc.envs.driving.routes import leaderboard_routes, random_route
from d2bc.envs.driving.vehicle import VehicleParams, VehicleState, body_outline, step_vehicle
from d2bc.errors import D2BCError
from d2bc.evaluate.rollouts import rollout
from d2bc.evaluate.sweep import top_checkpoints

_FOUND, _REASON = find_driving_data()
needs_maps = pytest.mark.skipif(_FOUND is None, reason=_REASON)
DATA = str(_FOUND)


@pytest.fixture(scope="module")
def town01():
    return load_town("Town01", DATA)


def _straight_sample(town) -> int:
    """A lane sample in the middle of a long straight, junction-free stretch."""
    lanes = town.lanes
    for n in range(0, len(lanes.xy), 7):
        near = town._tree.query_ball_point(lanes.xy[n], 15.0)
        same = [m for m in near if tuple(lanes.road_lane[m]) == tuple(lanes.road_lane[n])]
        if (
            len(same) >= 28
            and not lanes.junction[near].any()
            and np.ptp(np.unwrap(lanes.yaw[same])) < 0.01
        ):
            return n
    raise AssertionError("no straight lane found")


def _right(yaw: float) -> np.ndarray:
    return np.array([-math.sin(yaw), math.cos(yaw)])  # the vehicle's right (CARLA, y south)


def _monitor(town, raster, state, **kw) -> InfractionMonitor:
    config = InfractionConfig(route_deviation_m=None, **kw)
    return InfractionMonitor(town, raster, config, VehicleParams(), state)


# ------------------------------------------------------------------ infractions
@needs_maps
def test_roadside_width_comes_from_opendrive(town01):
    town, _ = town01
    assert town.roadside_width == pytest.approx(4.3)  # shoulder 0.3 m + sidewalk 4.0 m
    assert town.kerb_width == pytest.approx(0.3)  # the sidewalk (kerb) begins past the shoulder
    assert not town.has_parking
    assert load_town("Town02", DATA)[0].roadside_width == pytest.approx(4.3)


@needs_maps
def test_outside_lane_at_its_boundary_on_a_straight_road(town01):
    town, raster = town01
    n = _straight_sample(town)
    xy, yaw, width = town.lanes.xy[n], town.lanes.yaw[n], town.lanes.width[n]
    # Outward: away from the lane's neighbour (the opposite lane lies on its left).
    for offset, expected in ((width / 2 + 1.2, None), (width / 2 + 1.4, "outside_lane")):
        x, y = xy + _right(yaw) * offset
        state = VehicleState(float(x), float(y), float(yaw), 5.0)
        monitor = _monitor(town, raster, state, collision=False, wrong_lane=False)
        assert monitor.check(state, None) == expected, offset


@needs_maps
def test_outside_lane_uses_the_same_tolerance_in_junctions(town01):
    """The centre rule is one tolerance everywhere: a junction lane sample whose outward offset
    keeps the same lane as the nearest one obeys the same lane_width / 2 + 1.3 m."""
    import carla

    town, raster = town01
    lanes = town.lanes
    checked = 0
    for n in np.flatnonzero(lanes.junction)[::5]:
        xy, yaw, width = lanes.xy[n], lanes.yaw[n], lanes.width[n]
        results = []
        for offset in (width / 2 + 1.2, width / 2 + 1.4):
            x, y = xy + _right(yaw) * offset
            wp = town.map.get_waypoint(carla.Location(float(x), float(y), 0.0))
            if (wp.road_id, wp.lane_id) != tuple(lanes.road_lane[n]):
                break
            state = VehicleState(float(x), float(y), float(yaw), 5.0)
            monitor = _monitor(town, raster, state, collision=False, wrong_lane=False)
            loc = wp.transform.location
            results.append((math.hypot(x - loc.x, y - loc.y), monitor.check(state, None)))
        if len(results) == 2 and abs(results[0][0] - (width / 2 + 1.2)) < 0.05:
            assert results[0][1] is None and results[1][1] == "outside_lane"
            checked += 1
        if checked >= 3:
            break
    assert checked >= 3


@needs_maps
def test_crossing_the_centre_line_is_a_wrong_lane_at_once(town01):
    town, raster = town01
    n = _straight_sample(town)
    xy, yaw, width = town.lanes.xy[n], town.lanes.yaw[n], town.lanes.width[n]
    own = VehicleState(float(xy[0]), float(xy[1]), float(yaw), 5.0)
    x, y = xy - _right(yaw) * width  # the centre of the opposite lane, same heading
    across = VehicleState(float(x), float(y), float(yaw), 5.0)
    for relaxed in (False, True):
        monitor = _monitor(town, raster, own, collision=False, wrong_lane_relaxed=relaxed)
        assert monitor.check(own, None) is None
        assert monitor.check(across, None) == "wrong_lane"
    # Under the authors' termination it is recorded, ends nothing, and clears on return.
    monitor = _monitor(town, raster, own, collision=False, termination="authors")
    assert monitor.check(own, None) is None and monitor.check(across, None) is None
    assert monitor.lanes.wrong_lane and monitor.counts["wrong_lane"] == 1
    monitor.check(own, None)
    assert not monitor.lanes.wrong_lane


@needs_maps
def test_wrong_lane_after_a_junction_and_its_relaxed_grace(town01):
    town, raster = town01
    lanes = town.lanes
    # A junction sample followed (along the graph) by a non-junction one.
    n = next(
        i for i in np.flatnonzero(lanes.junction)
        if any(not lanes.junction[s] for s in town.graph.successors(i))
    )  # fmt: skip
    out = next(s for s in town.graph.successors(n) if not lanes.junction[s])
    for _ in range(5):  # a few metres past the junction
        out = next(iter(town.graph.successors(out)))
    inside = VehicleState(*map(float, lanes.xy[n]), float(lanes.yaw[n]), 5.0)
    backwards = VehicleState(*map(float, lanes.xy[out]), float(lanes.yaw[out] + math.pi), 5.0)
    strict = _monitor(town, raster, inside, collision=False)
    assert strict.check(inside, None) is None
    assert strict.check(backwards, None) == "wrong_lane"
    relaxed = _monitor(town, raster, inside, collision=False, wrong_lane_relaxed=True)
    relaxed.check(inside, None)
    endings = [relaxed.check(backwards, None) for _ in range(relaxed.config.relaxed_steps + 1)]
    assert endings[:-1] == [None] * relaxed.config.relaxed_steps and endings[-1] == "wrong_lane"


@needs_maps
def test_roadside_collision_when_the_body_passes_the_sidewalk(town01):
    town, raster = town01
    n = _straight_sample(town)
    xy, yaw, width = town.lanes.xy[n], town.lanes.yaw[n], town.lanes.width[n]
    half_body = VehicleParams().width / 2
    for beyond, expected in ((4.0, None), (4.6, "collision")):  # body edge past the lane edge
        x, y = xy + _right(yaw) * (width / 2 + beyond - half_body)
        state = VehicleState(float(x), float(y), float(yaw), 5.0)
        # The authors' termination: outside-lane is recorded, only the collision ends it.
        monitor = _monitor(town, raster, state, termination="authors")
        assert monitor.check(state, None) == expected, beyond
        assert monitor.counts["outside_lane"] == 1


@needs_maps
def test_kerb_collision_ends_at_the_sidewalk_and_is_counted_under_either_line(town01):
    town, raster = town01
    n = _straight_sample(town)
    xy, yaw, width = town.lanes.xy[n], town.lanes.yaw[n], town.lanes.width[n]
    half_body = VehicleParams().width / 2
    for beyond, kerb, roadside in ((0.2, None, None), (0.5, "collision", None)):
        x, y = xy + _right(yaw) * (width / 2 + beyond - half_body)
        state = VehicleState(float(x), float(y), float(yaw), 5.0)
        at_kerb = _monitor(town, raster, state, termination="authors", collision_at="kerb")
        assert at_kerb.check(state, None) == kerb, beyond
        at_roadside = _monitor(town, raster, state, termination="authors")
        assert at_roadside.check(state, None) == roadside, beyond
        assert at_roadside.counts["kerb_contact"] == (kerb is not None)
    with pytest.raises(D2BCError, match="collision_at"):
        InfractionConfig(collision_at="wall")


@needs_maps
def test_kerb_distance_is_the_distance_the_kerb_rule_would_end_at(town01):
    """Driving off the road to the right: the kerb-line episode ends where the roadside-line
    episode first touched the kerb, at exactly the distance it recorded."""

    def drive(collision_at: str) -> dict:
        config = DrivingConfig(town="Town01", horizon=200, data_dir=DATA).for_route_free()
        config = replace(config, infractions=replace(config.infractions, termination="authors",
                                                     collision_at=collision_at))  # fmt: skip
        env = DrivingEnv(config)
        x, y = town01[0].lanes.xy[_straight_sample(town01[0])]
        env.reset(options={"start": (float(x), float(y), float(town01[0].lanes.yaw[
            _straight_sample(town01[0])]))})  # fmt: skip
        info = {}
        for _ in range(200):
            _, _, terminated, truncated, info = env.step([0.15, 0.5])
            if terminated or truncated:
                break
        return info

    roadside, kerb = drive("roadside"), drive("kerb")
    assert kerb["ending"] == "collision" and kerb["distance"] < roadside["distance"]
    assert roadside["kerb_distance"] == pytest.approx(kerb["distance"])
    assert kerb["kerb_distance"] == pytest.approx(kerb["distance"])


def test_route_deviation_threshold_adapts_as_the_authors_terminal_does():
    gradual = RouteLateral(3.5)
    assert [gradual.deviated(d) for d in (0.5, 1.5, 2.5, 3.2, 3.5)] == [False] * 5
    assert gradual.deviated(3.6)  # above max(3.5, last 3.5) + 0.01
    jump = RouteLateral(3.5)
    jump.deviated(0.2)
    assert not jump.deviated(4.0)  # a jump > 0.8 m (a route switch): threshold 4.5
    assert not jump.deviated(4.0)  # then max(3.5, last): it may stay, not grow
    assert jump.deviated(4.3)
    assert RouteLateral(3.5).deviated(0.5) is False


@needs_maps
def test_blocked_after_90_seconds_standing_still(town01):
    town, _ = town01
    env = DrivingEnv(DrivingConfig(data_dir=DATA))
    route = random_route(town, np.random.default_rng(0), 100, 200)
    env.reset(options={"route": route})
    for _ in range(2000):
        *_, terminated, truncated, info = env.step([0.0, 0.0])
        if terminated or truncated:
            break
    assert info["ending"] == "blocked" and info["steps"] == 900


@needs_maps
@pytest.mark.parametrize("town_name", ["Town01", "Town02"])
def test_expert_is_clean_on_leaderboard_and_random_routes(town_name):
    """CARLA's steering response and Roach's criteria: the PID expert completes every route
    with no criterion ever active (not even one that would not terminate)."""
    env = DrivingEnv(DrivingConfig(town=town_name, data_dir=DATA, horizon=100_000))
    rng = np.random.default_rng(11)
    routes = leaderboard_routes(env.town, data_dir=DATA)
    routes += [random_route(env.town, rng, 250, 400, min_turns=2) for _ in range(3)]
    for route in routes:
        env.reset(options={"route": route})
        expert = PIDExpert(route.xy)
        for _ in range(100_000):
            *_, terminated, truncated, info = env.step(expert.act(env.state))
            if terminated or truncated:
                break
        assert info["ending"] == "route_completed", (route.name, info)
        assert info["outside_lane_steps"] == 0 and info["wrong_lane_steps"] == 0, route.name
        assert info["distance"] == pytest.approx(route.length, rel=0.03)


# ------------------------------------------------------------------ vehicle response
def _hold(state, steer, throttle, steps, p=VehicleParams()):
    for _ in range(steps):
        state = step_vehicle(state, steer, throttle, 0.0, p)
    return state


def test_steering_rate_limit_on_a_step_input():
    p = VehicleParams()
    state = VehicleState(0.0, 0.0, 0.0, 0.0)  # standing: the steering curve gives full lock
    steps = []
    for _ in range(5):
        state = step_vehicle(state, 1.0, 0.0, 0.0, p)
        steps.append(state.steer)
    np.testing.assert_allclose(steps, [0.25, 0.5, 0.75, 1.0, 1.0], atol=1e-9)  # 2.5 /s
    state = step_vehicle(state, -1.0, 0.0, 0.0, p)
    assert state.steer == pytest.approx(0.5)  # back toward zero at 5 /s
    state = _hold(state, -1.0, 0.0, 1, p)
    assert state.steer == pytest.approx(0.0, abs=1e-9)
    state = _hold(state, -1.0, 0.0, 1, p)
    assert state.steer == pytest.approx(-0.25)  # then away from zero at 2.5 /s again
    instant = step_vehicle(VehicleState(0.0, 0.0, 0.0, 0.0), 1.0, 0.0, 0.0, VehicleParams.instant())
    assert instant.steer == 1.0


def test_steering_curve_limits_steer_at_speed():
    from d2bc.envs.driving.vehicle import steering_scale

    # UE4 UWheeledVehicleMovementComponent4W's default keys: (0, 1), (20, .9), (60, .8), (120, .7).
    curve = VehicleParams().steering_curve
    assert steering_scale(0.0, curve) == 1.0
    assert steering_scale(10 / 3.6, curve) == pytest.approx(0.95)
    assert steering_scale(20 / 3.6, curve) == pytest.approx(0.9)
    assert steering_scale(40 / 3.6, curve) == pytest.approx(0.85)
    assert steering_scale(90 / 3.6, curve) == pytest.approx(0.75)
    assert steering_scale(200 / 3.6, curve) == pytest.approx(0.7)
    assert steering_scale(-20 / 3.6, curve) == pytest.approx(0.9)  # by speed, either way


def test_state_is_the_vehicle_centre_and_the_rear_axle_is_integrated():
    """A constant-curvature turn: the rear axle circles the turn centre at radius L / tan(d);
    the reported centre sits half a wheelbase ahead of it, as the BEV and the checks assume."""
    p = replace(VehicleParams(), friction=math.inf, steering_curve=((0.0, 1.0),))
    state = VehicleState(0.0, 0.0, 0.0, 3.0, steer=0.3)
    for _ in range(30):
        state = step_vehicle(VehicleState(state.x, state.y, state.yaw, 3.0, 0.3), 0.3, 0.0, 0.0, p)
    radius = p.wheelbase / math.tan(math.radians(p.max_steer_deg) * 0.3)
    b = p.rear_axle
    rear = (state.x - b * math.cos(state.yaw), state.y - b * math.sin(state.yaw))
    start_rear = (-b, 0.0)
    centre_of_turn = (start_rear[0], start_rear[1] + radius)  # positive steer: right, y south
    assert math.dist(rear, centre_of_turn) == pytest.approx(radius, rel=1e-3)
    assert b == pytest.approx(2.85 / 2)
    assert VehicleParams.instant().rear_axle == 0.0


def test_friction_caps_lateral_acceleration_at_full_lock():
    def lateral_g(p):
        state = VehicleState(0.0, 0.0, 0.0, 6.0)
        previous = state
        for _ in range(20):  # hold 6 m/s at full lock
            previous, state = state, step_vehicle(VehicleState(state.x, state.y, state.yaw, 6.0,
                                                               state.steer), 1.0, 0.0, 0.0, p)  # fmt: skip
        yaw_rate = (state.yaw - previous.yaw) / p.dt
        return state.speed * yaw_rate / 9.81

    carla = VehicleParams()
    assert lateral_g(carla) <= carla.friction + 1e-6
    assert lateral_g(carla) == pytest.approx(carla.friction, rel=0.02)  # saturated
    assert lateral_g(VehicleParams.instant()) > 3.0  # the old model: about 3.5 g


def test_noisy_steering_is_smoothed_by_the_rate_limit():
    rng = np.random.default_rng(0)
    commands = np.clip(rng.normal(0.0, 0.5, 100), -1, 1)

    def applied(p: VehicleParams) -> np.ndarray:
        out, state = [], VehicleState(0.0, 0.0, 0.0, 5.0)
        for c in commands:
            state = step_vehicle(state, float(c), 0.5, 0.0, p)
            out.append(state.steer)
        return np.abs(np.diff(out))

    limited = applied(VehicleParams())
    free = applied(replace(VehicleParams(), steer_rise_rate=math.inf, steer_fall_rate=math.inf))
    assert limited.max() <= 0.25 * 2 + 1e-9  # <= 0.5 per step (fall rate)
    assert free.max() > 0.5
    assert limited.mean() < 0.75 * free.mean()  # the same curve without the rate limit


def test_body_outline_is_the_carla_bounding_box():
    p = VehicleParams()
    points = np.array(body_outline(VehicleState(0.0, 0.0, 0.0), p))
    assert points[:, 0].max() == pytest.approx(2.4508) and points[:, 1].max() == pytest.approx(
        1.06415
    )


# ------------------------------------------------------------------ frame stacks
def test_stack_start_repeats_the_current_frame_for_the_first_three_steps():
    table = stack_indices(np.array([5, 7]), 4)
    assert table.tolist() == [
        [0, 0, 0, 0],
        [1, 1, 1, 1],
        [2, 2, 2, 2],
        [0, 1, 2, 3],
        [1, 2, 3, 4],
        [5, 5, 5, 5],
        [6, 6, 6, 6],
    ]
    first = stack_indices(np.array([3, 5]), 4, "first")
    assert first.tolist()[:3] == [[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 2]]


@pytest.mark.parametrize("start", ["current", "first"])
def test_training_and_rollout_stacks_are_identical_from_the_episode_start(tmp_path, start):
    from tests.conftest import make_store

    store = make_store(tmp_path / "s.zarr", episode_lengths=(6, 5))
    dataset = StackedFrameDataset(store, 4, grayscale=False, stack_start=start)
    frames = store.read("obs")
    for episode, (lo, hi) in enumerate(((0, 6), (6, 11))):
        online = FrameStack(4, grayscale=False, start=start)
        for t in range(lo, hi):
            obs = online.reset(frames[t]) if t == lo else online.push(frames[t])
            offline = dataset.get_batch(np.array([t]))["obs"][0].numpy()
            np.testing.assert_array_equal(obs, offline, err_msg=f"episode {episode} step {t}")


# ------------------------------------------------------------------ rollouts and selection
@needs_maps
def test_deterministic_rollouts_do_not_depend_on_the_batch(town01):
    """N rollouts of a deterministic policy from one start are identical to each other and to a
    single-vehicle rollout, though vehicles finish at different times in general."""
    from d2bc.envs.driving.bev import BEVConfig
    from d2bc.experiments.driving import route_free_start
    from d2bc.policies import PolicyConfig, build_policy
    from d2bc.policies.observation import ObservationSpec

    torch.manual_seed(0)
    config = PolicyConfig(kind="mse_bc", obs_shape=(4, 32, 32), encoder_channels=(8, 16),
                          encoder_pool=2, mse_hidden=(32, 32))  # fmt: skip
    policy = build_policy(config).eval()
    env_config = DrivingConfig(data_dir=DATA, horizon=80, bev=BEVConfig().scaled(32))
    env_config = env_config.for_route_free()
    start = {"start": route_free_start("Town01", DATA)}
    spec = ObservationSpec(4, True, "current", None, (4, 32, 32))
    many, _ = rollout(policy, env_config, [start] * 5, spec, seed=0)
    one, _ = rollout(policy, env_config, [start], spec, seed=0)
    for r in many:
        np.testing.assert_array_equal(r.trajectory, one[0].trajectory)
        assert (r.ending, r.steps, r.distance, r.steer_jitter) == (
            one[0].ending,
            one[0].steps,
            one[0].distance,
            one[0].steer_jitter,
        )
    # A stochastic policy padded to the same batch shape: the vehicle in row 0 draws the same
    # noise and computes the same numbers whether the other rows are vehicles or padding.
    stochastic = build_policy(replace(config, kind="diffusion_bc", num_heads=2)).eval()
    crowd, _ = rollout(stochastic, env_config, [start] * 3, spec, seed=0)
    alone, _ = rollout(stochastic, env_config, [start], spec, seed=0, batch_size=3)
    np.testing.assert_array_equal(crowd[0].trajectory, alone[0].trajectory)


def test_top_checkpoints_per_model_or_pooled():
    rows = [
        {"method": "M", "run": run, "epoch": e, "distance_m": d}
        for run, e, d in [("m-0", 1, 10), ("m-0", 2, 30), ("m-1", 1, 20), ("m-1", 2, 5)]
    ]
    assert top_checkpoints(rows, 1) == {"M": [("m-0", 2)]}
    assert top_checkpoints(rows, 1, per_run=True) == {"M": [("m-0", 2), ("m-1", 1)]}
