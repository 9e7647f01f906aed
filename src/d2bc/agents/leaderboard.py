"""A trained d2bc driving policy as a CARLA Leaderboard 1.0 agent.

    export TEAM_AGENT=$(python -c "import d2bc.agents.leaderboard as m; print(m.__file__)")
    export TEAM_CONFIG=agent.json       # {"policy": "runs/my-run", "town": "Town01",
                                        #  "data_dir": "...", "seed": 0}
    python ${LEADERBOARD_ROOT}/leaderboard/leaderboard_evaluator.py --track=MAP \\
        --agent=${TEAM_AGENT} --agent-config=${TEAM_CONFIG} --routes=... ...

The interface is the Leaderboard's `AutonomousAgent` (carla-simulator/leaderboard, branch
leaderboard-1.0, leaderboard/autoagents/autonomous_agent.py): `setup(path_to_conf_file)`,
`sensors()`, `set_global_plan(global_plan_gps, global_plan_world_coord)`, `run_step(input_data,
timestamp) -> carla.VehicleControl`, `destroy()`, and the module's `get_entry_point()`. With
the leaderboard package importable the agent derives from its class; without it (here, and in
the tests) from a stand-in with the same methods.

Each policy step the agent does what the embedded simulator does for its own rollouts, with the
same code: it localises the car (from the Leaderboard's GNSS and IMU readings, converted with
the town's geo-reference as CARLA's GNSS sensor converts them; the hero vehicle's true
transform only behind the explicit switch `"privileged_pose": true`, which a Leaderboard
submission may not use), follows its progress along the route (`routes.advance`, the route
rebuilt on the town's lane graph from the plan by `routes.route_from_plan`, which takes the
Leaderboard's dense, downsampled plan as well as a route file's waypoints), renders the
bird's-eye view from the town's map at the policy's resolution and palette
(`bev.BEVRenderer`, the route drawn for a route-conditioned policy), stacks frames as the
policy trained (`Policy.select_action`) and returns its (steer, throttle) as a
`carla.VehicleControl`.

Timing. Leaderboard 1.0 ticks the world at 20 Hz (`frame_rate = 20.0`); the policies were
trained at 10 Hz with a stack of 4 frames 0.1 s apart. The agent acts at the policy's control
rate from the simulation `timestamp` (`"control_hz"`, default 10) and holds its control
between, so each stacked frame is one policy step apart in simulation time, as in training.

Brake. The paper's action is (steer, throttle), so the control's brake is always 0: the car
slows only by coasting (throttle 0, brake 0 in CARLA; the embedded vehicle model's engine
braking and resistance, `envs.driving.vehicle`). It cannot stop hard for traffic.

The town is recognised from the server's OpenDRIVE string by its parsed header (extents) and
road count, or named with `"town"` in the configuration.

What `tests/test_leaderboard_agent.py` verifies, the embedded simulator playing the server:
(1) for a saved policy on a Leaderboard route, the agent called at 20 Hz ticks with GNSS and
IMU readings (no ground truth) and the plan as the Leaderboard hands it over (the route
interpolated to about 1 m, then `downsample_route`'s points) acts every second tick and holds
its control between, and every control it acts with equals the action of the embedded
rollout of the same policy, seed and route, step for step; (2) the route it rebuilds from
plans at 1 m, the Leaderboard's downsampling and 50 m is the route itself; (3) the town is
found from the OpenDRIVE string, and a foreign one is refused naming what was seen. What it
does not verify: CARLA's physics (the embedded kinematic model replaces it), its sensors'
noise and timing beyond the tick rate, the Leaderboard's own route planner (the plan here is
d2bc's route, interpolated), traffic, lights and the Leaderboard's infraction criteria.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from d2bc.envs.driving.bev import BEVConfig, BEVRenderer
from d2bc.envs.driving.env import display_raster, load_town, palette_of
from d2bc.envs.driving.infractions import CONTROL_HZ
from d2bc.envs.driving.routes import Route, advance, ahead_of, route_from_plan
from d2bc.errors import D2BCError

EARTH_RADIUS_M = 6378137.0  # CARLA's GNSS (LibCarla geom/GeoLocation): WGS84 equatorial radius

try:  # the Leaderboard's own base class, where it is installed
    from leaderboard.autoagents.autonomous_agent import AutonomousAgent, Track
except ImportError:  # a stand-in with its interface (leaderboard-1.0's autonomous_agent.py)
    from enum import Enum

    class Track(Enum):  # type: ignore[no-redef]
        SENSORS = "SENSORS"
        MAP = "MAP"

    class AutonomousAgent:  # type: ignore[no-redef]
        def __init__(self, path_to_conf_file: str) -> None:
            self.track = Track.SENSORS
            self._global_plan = None
            self._global_plan_world_coord = None
            self.setup(path_to_conf_file)

        def set_global_plan(self, global_plan_gps, global_plan_world_coord) -> None:
            self._global_plan = global_plan_gps
            self._global_plan_world_coord = global_plan_world_coord


def get_entry_point() -> str:
    return "D2BCAgent"


def gnss_to_xy(lat: float, lon: float, lat0: float = 0.0, lon0: float = 0.0) -> tuple[float, float]:
    """CARLA world (x, y) of a GNSS reading: the inverse of CARLA's Mercator conversion about
    the map's geo-reference (lat0, lon0; 0, 0 in Town01 and Town02)."""
    scale = math.cos(math.radians(lat0))
    mx0 = scale * math.radians(lon0) * EARTH_RADIUS_M
    my0 = scale * EARTH_RADIUS_M * math.log(math.tan(math.radians(90.0 + lat0) / 2))
    mx = scale * math.radians(lon) * EARTH_RADIUS_M
    my = scale * EARTH_RADIUS_M * math.log(math.tan(math.radians(90.0 + lat) / 2))
    return mx - mx0, -(my - my0)


def xy_to_gnss(x: float, y: float, lat0: float = 0.0, lon0: float = 0.0) -> tuple[float, float]:
    """(lat, lon) that CARLA's GNSS sensor reports at world (x, y) (no noise)."""
    scale = math.cos(math.radians(lat0))
    mx = scale * math.radians(lon0) * EARTH_RADIUS_M + x
    my = scale * EARTH_RADIUS_M * math.log(math.tan(math.radians(90.0 + lat0) / 2)) - y
    lon = math.degrees(mx / (EARTH_RADIUS_M * scale))
    lat = math.degrees(2 * math.atan(math.exp(my / (EARTH_RADIUS_M * scale)))) - 90.0
    return lat, lon


def compass_to_yaw(compass: float) -> float:
    """CARLA's IMU compass (radians clockwise from north, -y) -> yaw (radians from +x)."""
    return float(np.angle(np.exp(1j * (compass - math.pi / 2))))


def yaw_to_compass(yaw: float) -> float:
    return float((yaw + math.pi / 2) % (2 * math.pi))


class D2BCAgent(AutonomousAgent):
    """A saved d2bc driving policy behind the Leaderboard 1.0 agent interface."""

    def setup(self, path_to_conf_file: str) -> None:
        """`path_to_conf_file`: a JSON file {"policy": folder, "town": "Town01", "data_dir":
        folder with maps/, "seed": 0, "device": "cpu"}, or a policy folder itself."""
        from d2bc.policies import load_policy

        self.track = Track.MAP
        path = Path(path_to_conf_file)
        conf: dict[str, Any] = {"policy": str(path)}
        if path.is_file():
            try:
                conf = json.loads(path.read_text())
            except ValueError as exc:
                raise D2BCError(f"{path}: not a JSON agent configuration ({exc})") from exc
            if not isinstance(conf, dict) or "policy" not in conf:
                raise D2BCError(f"{path}: expected a JSON object with 'policy' (a folder)")
        self.conf = conf
        self.policy = load_policy(conf["policy"], conf.get("device", "cpu"))
        spec = self.policy.observation
        if spec is None or not str(spec.env_id or "").startswith("d2bc/BEVDriving"):
            raise D2BCError(f"{conf['policy']}: not a d2bc driving policy (trained on "
                            f"{spec.env_id if spec else 'an unknown environment'})")  # fmt: skip
        self.spec = spec
        self.route_conditioned = "-Route-" in spec.env_id  # `env.env_id`: ...-Route[-palette]-v0
        self.data_dir = conf.get("data_dir")
        self.seed = int(conf.get("seed", 0))
        self.route_ahead_m = float(conf.get("route_ahead_m", 60.0))  # DrivingConfig's default
        self.town_name = conf.get("town")
        self.control_hz = float(conf.get("control_hz", CONTROL_HZ))  # the policy's rate
        self.privileged = bool(conf.get("privileged_pose", False))  # ground truth: never submit
        if not (math.isfinite(self.control_hz) and self.control_hz > 0):
            raise D2BCError(f"{path}: control_hz = {self.control_hz!r}: expected a rate > 0 (Hz)")
        self.next_act: float | None = None  # simulation time of the next policy step
        self.held = None  # the control held between policy steps
        self.route: Route | None = None
        self.index = 0
        self.renderer = None
        self.policy.reset(seed=self.seed)

    def sensors(self) -> list[dict]:
        """GNSS and IMU for the pose, the speedometer, and the OpenDRIVE map (the MAP track)."""
        return [
            {"type": "sensor.other.gnss", "x": 0.0, "y": 0.0, "z": 0.0, "id": "gps"},
            {"type": "sensor.other.imu", "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0,
             "pitch": 0.0, "yaw": 0.0, "sensor_tick": 0.05, "id": "imu"},
            {"type": "sensor.speedometer", "reading_frequency": 20, "id": "speed"},
            {"type": "sensor.opendrive_map", "reading_frequency": 1e-6, "id": "hd_map"},
        ]  # fmt: skip

    # ------------------------------------------------------------------------ per step
    def _town(self, input_data: dict):
        if self.town_name is None:  # which of d2bc's towns the server's OpenDRIVE map is
            opendrive = input_data.get("hd_map", (None, {}))[1].get("opendrive", "")
            self.town_name = _match_town(opendrive, self.data_dir)
        town, _ = load_town(self.town_name, self.data_dir)
        return town

    def _start(self, input_data: dict) -> None:
        town = self._town(input_data)
        plan = self._global_plan_world_coord or []
        if self.route_conditioned and len(plan) < 2:
            raise D2BCError("D2BCAgent: a route-conditioned policy needs the route "
                            "(set_global_plan with at least two waypoints)")  # fmt: skip
        if len(plan) >= 2:
            self.route = route_from_plan(town, [_waypoint(t) for t, _ in plan], name="leaderboard")
        bev = BEVConfig(palette=palette_of(self.spec.env_id)).scaled(self.spec.size)
        self.renderer = BEVRenderer(display_raster(town.name, self.data_dir, bev.ppm), bev)

    def localise(self, input_data: dict) -> tuple[float, float, float]:
        """(x, y, yaw) of the car from the GNSS and IMU readings; with `privileged_pose` the
        hero vehicle's transform where the Leaderboard's CarlaDataProvider holds one."""
        hero = _hero_vehicle() if self.privileged else None
        if hero is not None:
            t = hero.get_transform()
            return t.location.x, t.location.y, math.radians(t.rotation.yaw)
        lat, lon = input_data["gps"][1][:2]
        compass = float(input_data["imu"][1][-1])
        x, y = gnss_to_xy(float(lat), float(lon))
        return x, y, compass_to_yaw(0.0 if math.isnan(compass) else compass)

    def run_step(self, input_data: dict, timestamp: float):
        """The control for this tick: a new policy step once per 1 / control_hz seconds of
        simulation time, the held control on the ticks between."""
        if self.held is not None and timestamp < self.next_act - 1e-6:
            return self.held
        period = 1.0 / self.control_hz
        self.next_act = timestamp + period if self.next_act is None else self.next_act + period
        while self.next_act <= timestamp + 1e-6:  # ticks were skipped: back on the grid
            self.next_act += period
        self.held = self._act(input_data)
        return self.held

    def _act(self, input_data: dict):
        if self.renderer is None:
            self._start(input_data)
        x, y, yaw = self.localise(input_data)
        route_xy = None
        if self.route is not None:
            self.index = advance(self.route, self.index, x, y)
            if self.route_conditioned:
                route_xy = ahead_of(self.route, self.index, self.route_ahead_m)
        frame = self.renderer.render(x, y, yaw, route_xy)
        steer, throttle = (float(v) for v in self.policy.select_action(frame)[:2])
        return _control(steer, throttle)

    def destroy(self) -> None:
        self.renderer = None
        self.route = None
        self.next_act = self.held = None


def _waypoint(transform) -> tuple[float, float, float]:
    return (float(transform.location.x), float(transform.location.y),
            math.radians(float(transform.rotation.yaw)))  # fmt: skip


def _hero_vehicle():
    try:
        from srunner.scenariomanager.carla_data_provider import CarlaDataProvider
    except ImportError:
        return None
    return CarlaDataProvider.get_hero_actor()


def _control(steer: float, throttle: float):
    import carla

    return carla.VehicleControl(throttle=throttle, steer=steer, brake=0.0)


def opendrive_signature(opendrive: str) -> tuple:
    """What identifies a town's OpenDRIVE map whatever its formatting: the header's extents
    (north, south, east, west, rounded to 1 cm) and the number of roads."""
    import re

    header = re.search(r"<header\b([^>]*)>", opendrive)
    attrs = dict(re.findall(r'(\w+)="([^"]*)"', header[1])) if header else {}
    try:
        extents = tuple(round(float(attrs[k]), 2) for k in ("north", "south", "east", "west"))
    except (KeyError, ValueError):
        extents = ()
    return extents, len(re.findall(r"<road\b", opendrive))


def _match_town(opendrive: str, data_dir: str | None) -> str:
    from d2bc.envs.driving.assets import resolve_asset

    seen = opendrive_signature(opendrive)
    for name in ("Town01", "Town02"):
        if opendrive_signature(Path(resolve_asset(name, data_dir=data_dir)).read_text()) == seen:
            return name
    extents, roads = seen
    raise D2BCError(f"D2BCAgent: the server's OpenDRIVE map (header extents {extents or 'none'}, "
                    f"{roads} roads) is none of d2bc's towns (Town01, Town02); give \"town\" in "
                    "the agent configuration")  # fmt: skip
