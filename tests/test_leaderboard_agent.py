"""The Leaderboard agent, tested by equivalence: the embedded simulator plays the CARLA server,
handing the agent each tick what the Leaderboard would (GNSS, IMU compass, speed, the route
plan), and the agent's controls must equal the embedded rollout's actions step for step."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import driving_data_or_skip, tiny_policy_config
from d2bc.agents.leaderboard import (
    D2BCAgent,
    compass_to_yaw,
    get_entry_point,
    gnss_to_xy,
    xy_to_gnss,
    yaw_to_compass,
)
from d2bc.errors import D2BCError

DATA = driving_data_or_skip()


def test_gnss_and_compass_conversions_invert_carlas():
    rng = np.random.default_rng(0)
    for x, y, yaw in rng.uniform((-50, -350, -math.pi), (420, 30, math.pi), (50, 3)):
        lat, lon = xy_to_gnss(x, y)
        assert gnss_to_xy(lat, lon) == pytest.approx((x, y), abs=1e-6)
        assert compass_to_yaw(yaw_to_compass(yaw)) == pytest.approx(yaw, abs=1e-12)
    # CARLA's frame: +x is east (longitude grows), +y is south (latitude falls), north is
    # compass 0 and yaw -90 degrees
    assert xy_to_gnss(100.0, 0.0)[1] > 0 and xy_to_gnss(0.0, 100.0)[0] < 0
    assert compass_to_yaw(0.0) == pytest.approx(-math.pi / 2)
    assert get_entry_point() == "D2BCAgent"


def _saved_policy(tmp_path, env_id: str, size: int = 32):
    from d2bc.policies import build_policy, save_policy
    from d2bc.policies.observation import ObservationSpec

    config = replace(tiny_policy_config("diffusion_2bc", channels=4, size=size), action_dim=2,
                     action_low=(-1.0, 0.0), action_high=(1.0, 1.0),
                     action_names=("steer", "throttle"))  # fmt: skip
    import torch

    torch.manual_seed(1)
    policy = build_policy(config)
    with torch.no_grad():  # throttle well above zero so that the car moves
        for p in policy.parameters():
            p.mul_(0.5)
    return save_policy(policy, tmp_path / "policy",
                       observation=ObservationSpec(4, True, "current", env_id, (4, size, size)))  # fmt: skip


def leaderboard_plan(town, route, spacing_m: float = 50.0):
    """The plan the Leaderboard hands an agent for `route`: the route interpolated to about
    1 m (d2bc's lane samples), its road option per point (a junction's, else LANEFOLLOW),
    then leaderboard-1.0's `downsample_route`: the first point, each change of option
    (entering or leaving a junction), a point after every `spacing_m` metres, the last."""
    option = ["JUNCTION" if town.lanes.junction[n] else "LANEFOLLOW" for n in route.nodes]
    keep, dist = [0], 0.0
    for i in range(1, len(route.xy)):
        dist += float(np.hypot(*(route.xy[i] - route.xy[i - 1])))
        if option[i] != option[i - 1] or dist > spacing_m or i == len(route.xy) - 1:
            keep.append(i)
            dist = 0.0
    return [(float(route.xy[i, 0]), float(route.xy[i, 1]), float(route.yaw[i])) for i in keep]


@pytest.mark.parametrize("town_name", ["Town01", "Town02"])
def test_the_route_is_rebuilt_from_dense_and_downsampled_plans(town_name):
    """Fed back as a plan at 1 m, as the Leaderboard downsamples it, and (Town01, whose
    blocks are longer) at 50 m, every Leaderboard route comes back as itself; the earlier
    `route_through` made them 2.7-190x too long where coincident lane samples overlap."""
    from d2bc.envs.driving.env import load_town
    from d2bc.envs.driving.routes import leaderboard_routes, route_from_plan, route_through

    town, _ = load_town(town_name, DATA)
    for route in leaderboard_routes(town, data_dir=DATA):
        every = [
            (float(x), float(y), float(w)) for (x, y), w in zip(route.xy, route.yaw, strict=True)
        ]
        plans = {"1 m": every, "leaderboard": leaderboard_plan(town, route)}
        if town_name == "Town01":
            plans["50 m"] = every[::50] + every[-1:]
        for label, plan in plans.items():
            rebuilt = route_from_plan(town, plan, route.name)
            assert rebuilt.length == pytest.approx(route.length, rel=0.005), (route.name, label)
            far = np.hypot(*(rebuilt.xy[:, None] - route.xy[None]).transpose(2, 0, 1)).min(1)
            assert far.max() < 0.5, (route.name, label)
    assert route_through(town, every[::50] + every[-1:]).length > 1.2 * route.length  # before


def test_the_agents_controls_equal_the_embedded_rollouts_step_for_step(tmp_path):
    """At the Leaderboard's 20 Hz ticks, with GNSS and IMU and the Leaderboard's plan."""
    import carla

    from d2bc.envs.driving.assets import resolve_asset
    from d2bc.envs.driving.bev import BEVConfig
    from d2bc.envs.driving.env import DrivingConfig, DrivingEnv, load_town
    from d2bc.envs.driving.routes import parse_leaderboard_routes, route_through
    from d2bc.envs.driving.vector import DrivingVectorEnv
    from d2bc.evaluate.runner import policy_decider, run_episodes
    from d2bc.policies import load_policy
    from d2bc.policies.io import read_observation_spec

    path = _saved_policy(tmp_path, "d2bc/BEVDriving-Town01-Route-v0")
    town, _ = load_town("Town01", DATA)
    (first, *_) = parse_leaderboard_routes(resolve_asset("routes_training", data_dir=DATA),
                                           "Town01")  # fmt: skip
    route = route_through(town, first["waypoints"], name="leaderboard-0")
    config = DrivingConfig(town="Town01", bev=BEVConfig().scaled(32), horizon=120,
                           data_dir=DATA)  # fmt: skip
    # the embedded rollout, as every evaluation drives it (10 Hz)
    policy, spec = load_policy(path), read_observation_spec(path)
    decide, actions = policy_decider(policy, 7, 1), []

    def recorded(obs):
        actions.append(decide(obs)[0].copy())
        return actions[-1][None]

    episodes = run_episodes(recorded, DrivingVectorEnv(1, config), [{"route": route}], spec, 120)
    steps = int(episodes.steps[0])
    assert steps >= 30, episodes.infos[0]["ending"]
    # the agent, the embedded simulator playing the server at the Leaderboard's 20 Hz
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps({"policy": str(path), "town": "Town01", "data_dir": DATA,
                                "seed": 7}))  # fmt: skip
    agent = D2BCAgent(str(conf))
    plan = [(carla.Transform(carla.Location(x=x, y=y), carla.Rotation(yaw=math.degrees(yaw))),
             "LANEFOLLOW") for x, y, yaw in leaderboard_plan(town, route)]  # fmt: skip
    agent.set_global_plan([({"lat": xy_to_gnss(t.location.x, t.location.y)[0]}, o)
                           for t, o in plan], plan)  # fmt: skip
    server = DrivingEnv(config)
    server.reset(options={"route": route})
    acted, held = [], 0
    for tick in range(2 * steps):  # the world ticks at 20 Hz; the embedded model steps 0.1 s
        st = server.state
        lat, lon = xy_to_gnss(st.x, st.y)
        input_data = {"gps": (tick, np.array([lat, lon, 0.0])),
                      "imu": (tick, np.array([0, 0, 9.81, 0, 0, 0, yaw_to_compass(st.yaw)])),
                      "speed": (tick, {"speed": st.speed})}  # fmt: skip
        control = agent.run_step(input_data, tick * 0.05)
        assert isinstance(control, carla.VehicleControl) and control.brake == 0.0
        if tick % 2 == 0:
            acted.append((control.steer, control.throttle))
        else:  # between policy steps the control is held
            assert (control.steer, control.throttle) == acted[-1]
            held += 1
            server.step(np.array(acted[-1], np.float32))
    agent.destroy()
    np.testing.assert_array_equal(np.array(acted, np.float32), np.array(actions[:steps]))
    assert held == steps and agent.route is None and server.route_index > 10


def test_the_agent_recognises_its_town_by_the_map_not_its_bytes(tmp_path):
    from d2bc.agents.leaderboard import _match_town
    from d2bc.envs.driving.assets import resolve_asset

    text = Path(resolve_asset("Town02", data_dir=DATA)).read_text()
    assert _match_town(text.replace("    ", "\t").replace("\n", "\r\n"), DATA) == "Town02"
    foreign = text.replace('north="', 'north="1').replace("<road ", "<road  ", 1)
    with pytest.raises(D2BCError, match=r"header extents .* 84 roads\) is none of d2bc's towns"):
        _match_town(foreign, DATA)
    conf = tmp_path / "bad.json"
    path = _saved_policy(tmp_path, "d2bc/BEVDriving-Town01-Route-v0")
    conf.write_text(json.dumps({"policy": str(path), "control_hz": 0}))
    with pytest.raises(D2BCError, match=r"control_hz = 0\.0: expected a rate > 0"):
        D2BCAgent(str(conf))


def test_a_bad_agent_configuration_is_one_line(tmp_path):
    (tmp_path / "agent.json").write_text("{not json")
    with pytest.raises(D2BCError, match="not a JSON agent configuration"):
        D2BCAgent(str(tmp_path / "agent.json"))
    path = _saved_policy(tmp_path, "CarRacing-v3")
    with pytest.raises(D2BCError, match="not a d2bc driving policy"):
        D2BCAgent(str(path))


def test_ground_truth_pose_only_behind_the_explicit_switch(tmp_path, monkeypatch):
    from types import SimpleNamespace

    import d2bc.agents.leaderboard as module

    true = SimpleNamespace(
        location=SimpleNamespace(x=10.0, y=20.0), rotation=SimpleNamespace(yaw=90.0)
    )
    monkeypatch.setattr(
        module, "_hero_vehicle", lambda: SimpleNamespace(get_transform=lambda: true)
    )
    path = _saved_policy(tmp_path, "d2bc/BEVDriving-Town01-Route-v0")
    lat, lon = xy_to_gnss(100.0, -50.0)
    readings = {"gps": (0, np.array([lat, lon, 0.0])),
                "imu": (0, np.array([0, 0, 9.81, 0, 0, 0, yaw_to_compass(0.0)]))}  # fmt: skip
    for privileged, expected in ((False, (100.0, -50.0, 0.0)), (True, (10.0, 20.0, math.pi / 2))):
        conf = tmp_path / f"agent-{privileged}.json"
        conf.write_text(json.dumps({"policy": str(path), "privileged_pose": privileged}))
        assert D2BCAgent(str(conf)).localise(readings) == pytest.approx(expected, abs=1e-6)


def test_the_agents_brake_free_control_coasts_as_carla_does():
    """The agent's control is VehicleControl(throttle, steer, brake=0): with the throttle
    released the car coasts (CARLA: engine braking and resistance, no brake), slowing gently
    and never backwards; the embedded model does the same with brake 0, and a brake would
    stop it far sooner."""
    from d2bc.agents.leaderboard import _control
    from d2bc.envs.driving.vehicle import VehicleState, step_vehicle

    control = _control(0.0, 0.0)
    assert (control.throttle, control.brake) == (0.0, 0.0)
    state = braked = VehicleState(0.0, 0.0, 0.0, 6.0)
    speeds = []
    for _ in range(20):  # 2 s
        state = step_vehicle(state, 0.0, control.throttle, control.brake)
        braked = step_vehicle(braked, 0.0, 0.0, 1.0)
        speeds.append(state.speed)
    assert all(a > b for a, b in itertools.pairwise(speeds))  # slows every step
    assert 2.0 < speeds[-1] < 6.0  # ... gently: about 1.4 m/s^2 (engine braking + resistance)
    assert braked.speed < 0.5 * speeds[-1]
