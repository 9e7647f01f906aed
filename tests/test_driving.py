"""The embedded driving simulator on CARLA's Town01 / Town02 (maps read from ../shared)."""

from __future__ import annotations

import math
import shutil
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from conftest import driving_data_or_skip
from d2bc.envs.driving import ENV_IDS, DrivingConfig, DrivingEnv
from d2bc.envs.driving.assets import resolve_asset
from d2bc.envs.driving.bev import BEVConfig, BEVRenderer
from d2bc.envs.driving.env import load_town
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.routes import (
    Route,
    leaderboard_routes,
    parse_leaderboard_routes,
    random_route,
    route_through,
)
from d2bc.envs.driving.vehicle import VehicleParams, VehicleState, step_vehicle
from d2bc.errors import D2BCError

DATA = driving_data_or_skip()
SHARED = Path(DATA)
BLUE, MAGENTA, YELLOW, BLACK = (0, 0, 255), (255, 0, 255), (255, 255, 0), (0, 0, 0)


@pytest.fixture(scope="module")
def town01():
    return load_town("Town01", DATA)


def make_env(**kw) -> DrivingEnv:
    return DrivingEnv(DrivingConfig(data_dir=DATA, **kw))


def straight_route(town, length: float = 60.0) -> Route:
    """A route along a straight, junction-free stretch of lane."""
    rng = np.random.default_rng(0)
    while True:
        route = random_route(town, rng, length, length + 1)
        if not town.lanes.junction[route.nodes].any() and np.ptp(np.unwrap(route.yaw)) < 0.05:
            return route


# ------------------------------------------------------------------ maps and routes
def test_maps_load_from_the_data_dir():
    for name in ("Town01", "Town02"):
        path = resolve_asset(name, data_dir=DATA, download=False)
        assert path == SHARED / "maps" / f"{name}.xodr"


def test_sha256_mismatch_is_refused(tmp_path):
    bad = tmp_path / "maps" / "Town01.xodr"
    bad.parent.mkdir()
    shutil.copy(SHARED / "maps" / "Town01.xodr", bad)
    with open(bad, "ab") as f:
        f.write(b" ")
    with pytest.raises(D2BCError, match=r"sha256 .* does not match"):
        resolve_asset("Town01", data_dir=tmp_path, download=False)


def test_missing_map_says_where_to_put_it(tmp_path, monkeypatch):
    monkeypatch.delenv("D2BC_DATA_DIR", raising=False)
    monkeypatch.setenv("D2BC_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.raises(D2BCError, match=r"Town02 not found.*maps/Town02\.xodr"):
        resolve_asset("Town02", data_dir=tmp_path, download=False)


def test_maps_are_found_in_the_user_cache_as_users_find_them(tmp_path, monkeypatch):
    monkeypatch.delenv("D2BC_DATA_DIR", raising=False)
    monkeypatch.setenv("D2BC_CACHE_DIR", str(tmp_path / "cache"))
    shutil.copytree(SHARED / "routes", tmp_path / "cache" / "routes")
    path = resolve_asset("routes_training", download=False)
    assert path == tmp_path / "cache" / "routes" / "leaderboard1_routes_training.xml"
    with open(path, "ab") as f:
        f.write(b"<!-- edited -->")
    with pytest.raises(D2BCError, match=r"sha256 .* does not match"):
        resolve_asset("routes_training", download=False)


def test_lane_graph_is_strongly_connected(town01):
    import networkx as nx

    town, _ = town01
    assert nx.is_strongly_connected(town.graph)
    steps = [d["length"] for *_, d in town.graph.edges(data=True)]
    assert max(steps) < 1.5  # dense, about 1 m


def test_leaderboard_routes_parse_and_connect(town01):
    town, _ = town01
    parsed = parse_leaderboard_routes(resolve_asset("routes_training", data_dir=DATA), "Town01")
    assert len(parsed) == 10
    routes = leaderboard_routes(town, resolve_asset("routes_training", data_dir=DATA))
    for spec, route in zip(parsed, routes, strict=True):
        start, goal = spec["waypoints"][0], spec["waypoints"][-1]
        assert np.hypot(*(route.xy[0] - start[:2])) < 3.0
        assert np.hypot(*(route.xy[-1] - goal[:2])) < 3.0
        assert np.hypot(*np.diff(route.xy, axis=0).T).max() < 1.5
        assert route.length > np.hypot(*np.subtract(goal[:2], start[:2]))


def test_shortest_route_between_two_points(town01):
    town, _ = town01
    route = straight_route(town)
    direct = route_through(town, [(*route.xy[0], route.yaw[0]), (*route.xy[-1], route.yaw[-1])])
    assert direct.length == pytest.approx(route.length, rel=0.05)


def test_random_routes_are_seeded_and_constrained(town01):
    town, _ = town01
    a = random_route(town, np.random.default_rng(3), 200, 400, min_turns=1)
    b = random_route(town, np.random.default_rng(3), 200, 400, min_turns=1)
    assert a.nodes == b.nodes and a.length >= 200


# ------------------------------------------------------------------ rendering
def test_bev_colours_and_heading_up_orientation(town01):
    town, raster = town01
    renderer = BEVRenderer(raster, BEVConfig())
    route = straight_route(town)
    north = np.nonzero(np.cos(town.lanes.yaw + math.pi / 2) > 0.999)[0]  # heading -y (north)
    node = next(n for n in north if not town.lanes.junction[n])
    x, y = town.lanes.xy[node]
    image = renderer.render(x, y, town.lanes.yaw[node])
    assert image.shape == (192, 192, 3)
    colours = {tuple(c) for c in image.reshape(-1, 3)}
    assert colours <= {BLACK, BLUE, MAGENTA}
    ego_row = 192 - 40
    assert tuple(image[ego_row, 96]) in (BLUE, MAGENTA)  # the ego stands on its lane
    ahead = image[ego_row - 60 : ego_row - 10, 96]
    assert np.all(np.any(ahead != 0, axis=1))  # the lane continues straight up
    with_route = renderer.render(*route.xy[0], route.yaw[0], route.xy)
    assert YELLOW in {tuple(c) for c in with_route.reshape(-1, 3)}
    column = np.nonzero(np.all(with_route == YELLOW, axis=-1).any(axis=0))[0]
    assert abs(column.mean() - 96) < 6  # the route runs up through the ego
    rows = np.nonzero(np.all(with_route == YELLOW, axis=-1).any(axis=1))[0]
    assert rows.max() <= ego_row + 4  # and starts at the ego: nothing drawn behind it


def test_the_two_palettes_draw_one_raster_in_their_sources_grey_levels(town01):
    """Policies see the luma: the paper's colours give road 29, lane boundaries 105 and route
    226; the authors' palette gives road 76, lane lines 105, broken markings 89 and route 226,
    pixel for pixel on the same labels; another palette is another environment id."""
    from d2bc.data.frames import to_grayscale
    from d2bc.envs.driving.env import env_id, palette_of

    town, raster = town01
    route = straight_route(town)
    grey = {}
    for palette in ("paper", "authors"):
        renderer = BEVRenderer(raster, BEVConfig(palette=palette))
        image = renderer.render(*route.xy[0], route.yaw[0], route.xy)
        grey[palette] = to_grayscale(image[None])[0].astype(int).reshape(-1)
    assert set(grey["paper"]) == {0, 29, 105, 226}
    assert set(grey["authors"]) == {0, 76, 89, 105, 226}
    pairs = set(zip(grey["paper"], grey["authors"], strict=True))
    assert pairs == {(0, 0), (29, 76), (105, 105), (105, 89), (226, 226)}
    ids = {p: env_id("Town01", False, p) for p in ("paper", "authors")}
    assert ids["paper"] == "d2bc/BEVDriving-Town01-RouteFree-v0"
    assert ids["authors"] == "d2bc/BEVDriving-Town01-RouteFree-authors-v0"
    assert {p: palette_of(i) for p, i in ids.items()} == {"paper": "paper", "authors": "authors"}
    assert palette_of(None) == "paper"


def test_scaled_bev_keeps_the_field_of_view():
    cfg = BEVConfig().scaled(64)
    assert cfg.size / cfg.ppm == pytest.approx(192 / 5.0)
    assert cfg.ego_from_bottom == round(40 / 3)


# ------------------------------------------------------------------ vehicle
def test_bicycle_straight_line():
    p = VehicleParams.instant()
    state, travelled = VehicleState(0.0, 0.0, 0.0, 5.0), 0.0
    for _ in range(10):
        state = step_vehicle(state, 0.0, 0.3, 0.0, p)
        travelled += state.speed * p.dt
    assert state.y == pytest.approx(0.0) and state.yaw == 0.0
    assert state.x == pytest.approx(travelled)
    assert state.speed < 5.0  # 0.3 throttle (1.05 m/s^2) is below the resistance at 5 m/s


def test_bicycle_circle_radius_matches_the_steering_geometry():
    p = VehicleParams.instant()
    steer = 0.2
    radius = p.wheelbase / math.tan(math.radians(p.max_steer_deg) * steer)
    state = VehicleState(0.0, 0.0, 0.0, 4.0)
    points = []
    for _ in range(400):
        # hold speed: throttle that balances resistance at 4 m/s
        state = VehicleState(state.x, state.y, state.yaw, 4.0)
        state = step_vehicle(state, steer, 0.5, 0.0, p)
        points.append((state.x, state.y))
    xy = np.array(points)
    centre = (0.0, radius)  # positive steer turns right: clockwise, towards +y
    r = np.hypot(*(xy - centre).T)
    assert r.mean() == pytest.approx(radius, rel=0.03) and r.std() < 0.05 * radius


def test_bicycle_is_deterministic_and_never_reverses():
    a = b = VehicleState(1.0, 2.0, 0.3, 2.0)
    for _ in range(50):
        a, b = step_vehicle(a, 0.5, 0.0), step_vehicle(b, 0.5, 0.0)
    assert a == b and a.speed == 0.0


def drive_until_end(env, policy, max_steps=5000):
    for _ in range(max_steps):
        *_, terminated, truncated, info = env.step(policy(env))
        if terminated or truncated:
            return info
    raise AssertionError("episode did not end")


def test_horizon_truncates(town01):
    env = make_env(horizon=30)
    env.reset(options={"route": straight_route(town01[0], 200)})
    expert = PIDExpert(env.route.xy)
    info = drive_until_end(env, lambda e: expert.act(e.state))
    assert info["ending"] == "horizon" and info["infraction"] is None and info["steps"] == 30
    assert info["distance"] > 0


def test_legacy_testbed_keeps_the_wheel_rule_and_instant_steering(town01):
    """d2bc 0.1's testbed stays one option away: steering off the lane ends in `off_road`
    (a wheel 0.25 m outside), long before Roach's centre rule would end it."""
    route = straight_route(town01[0])
    endings = {}
    for testbed in ("legacy", "carla"):
        config = DrivingConfig(data_dir=DATA).with_testbed(testbed)
        infractions = replace(config.infractions, route_deviation_m=None, wrong_lane=False)
        env = DrivingEnv(replace(config, infractions=infractions))
        env.reset(options={"route": route})
        endings[testbed] = drive_until_end(env, lambda e: [1.0, 0.5])
    assert endings["legacy"]["ending"] == "off_road"
    assert endings["carla"]["ending"] in ("outside_lane", "collision")
    assert endings["legacy"]["steps"] < endings["carla"]["steps"]


# ------------------------------------------------------------------ expert and interfaces
# The expert on every Leaderboard route: tests/test_fidelity.py (with the criteria counts).


def test_gymnasium_env_checker_and_registry():
    from gymnasium.utils.env_checker import check_env

    assert len(ENV_IDS) == 4
    env = gym.make("d2bc/BEVDriving-Town02-Route-v0", data_dir=DATA, bev=BEVConfig().scaled(64))
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    free = gym.make("d2bc/BEVDriving-Town01-RouteFree-v0", data_dir=DATA).unwrapped
    assert not free.config.route_conditioned and free.config.infractions.route_deviation_m is None


def test_vector_env_steps_all_vehicles_with_one_call(town01):
    from d2bc.envs.driving.vector import DrivingVectorEnv
    from d2bc.evaluate.runner import run_episodes
    from d2bc.policies.observation import ObservationSpec

    town, _ = town01
    routes = [random_route(town, np.random.default_rng(i), 50, 80) for i in range(3)]
    venv = DrivingVectorEnv(3, DrivingConfig(data_dir=DATA, horizon=40, bev=BEVConfig().scaled(64)))
    experts = [PIDExpert(r.xy) for r in routes]
    calls = []

    def decide(obs):
        calls.append(obs.shape)
        return np.stack([ex.act(env.state) for ex, env in zip(experts, venv.envs, strict=True)])

    spec = ObservationSpec(4, True, "current", None, (4, 64, 64))
    episodes = run_episodes(decide, venv, [{"route": r} for r in routes], spec, max_steps=100)
    assert all(shape == (3, 4, 64, 64) for shape in calls) and len(calls) == 40
    assert [i["ending"] for i in episodes.infos] == ["horizon"] * 3
    assert episodes.steps.tolist() == [40] * 3 and episodes.action_jitter.shape == (3, 2)
    assert np.isnan(episodes.rewards[:, 40:]).all() and np.isfinite(episodes.rewards[:, :40]).all()


def test_drive_command_writes_an_mp4_or_a_gif_and_the_summary(tmp_path):
    import json

    import imageio_ffmpeg
    from PIL import Image

    from d2bc.cli import main

    args = ["drive", "--town", "Town02", "--route", "leaderboard:2", "--max-steps", "60",
            "--data-dir", DATA, "--no-progress"]  # fmt: skip
    assert main([*args, "--out", str(tmp_path / "mp4")]) == 0
    summary = json.loads((tmp_path / "mp4" / "summary.json").read_text())
    assert summary["ending"] == "horizon" and summary["steps"] == 60 and summary["distance_m"] > 0
    assert summary["video"].endswith("rollout.mp4")
    reader = imageio_ffmpeg.read_frames(str(tmp_path / "mp4" / "rollout.mp4"))
    meta = next(reader)
    frames = list(reader)
    assert len(frames) == 60 and meta["size"] == (768, 384) and meta["fps"] == 10
    assert main([*args, "--video", "gif", "--out", str(tmp_path / "gif")]) == 0
    gif = Image.open(tmp_path / "gif" / "rollout.gif")
    durations = []  # Pillow merges identical neighbours (the car at rest) into one frame
    for i in range(gif.n_frames):
        gif.seek(i)
        durations.append(gif.info["duration"])
    assert sum(durations) == 6000 and gif.size == (384 + gif.size[1], 384)
    assert sorted(p.name for p in (tmp_path / "gif").iterdir()) == ["rollout.gif", "summary.json"]


def test_drive_with_a_saved_policy_builds_its_stacked_input(tmp_path):
    import json

    import torch

    from d2bc.cli import main
    from d2bc.policies import DiffusionConfig, PolicyConfig, build_policy, save_policy
    from d2bc.policies.observation import ObservationSpec

    torch.manual_seed(0)
    config = PolicyConfig(kind="diffusion_bc", obs_shape=(4, 48, 48), encoder_channels=(8, 16), encoder_pool=2,
                          num_heads=2, diffusion=DiffusionConfig(num_steps=4))  # fmt: skip
    spec = ObservationSpec(4, True, "current", "d2bc/BEVDriving-Town01-Route-v0", (4, 48, 48))
    save_policy(build_policy(config), tmp_path / "policy", observation=spec)
    code = main(["drive", "--policy", str(tmp_path / "policy"), "--town", "Town01", "--max-steps", "12",
                 "--data-dir", DATA, "--out", str(tmp_path / "out"), "--no-progress"])  # fmt: skip
    assert code == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert 1 <= summary["steps"] <= 12 and summary["policy"].endswith("policy")
    # a run folder (as the README says) drives its final policy, policy/
    save_policy(build_policy(config), tmp_path / "run" / "policy", observation=spec)
    code = main(["drive", "--policy", str(tmp_path / "run"), "--town", "Town01", "--max-steps", "5",
                 "--data-dir", DATA, "--out", str(tmp_path / "out-run"), "--no-progress"])  # fmt: skip
    assert code == 0
    summary = json.loads((tmp_path / "out-run" / "summary.json").read_text())
    assert summary["policy"] == str(tmp_path / "run" / "policy")
    # a policy whose observation does not fit its network: refused, nothing written
    wrong = ObservationSpec(4, True, "current", "d2bc/BEVDriving-Town01-Route-v0", (4, 32, 32))
    save_policy(build_policy(config), tmp_path / "wrong", observation=wrong)
    code = main(["drive", "--policy", str(tmp_path / "wrong"), "--max-steps", "5",
                 "--data-dir", DATA, "--out", str(tmp_path / "out-wrong"), "--no-progress"])  # fmt: skip
    assert code == 2 and not (tmp_path / "out-wrong").exists()
