"""The embedded driving environment: a gymnasium Env over a CARLA town's real road network.

Observation: the ego BEV image (H, W, 3) uint8. Action: (steer in [-1, 1], throttle in [0, 1]),
applied for 0.1 s (`vehicle.py`: CARLA's steering response by default). Episodes end at an
infraction that the termination variant counts (terminated; `infractions.py`), at route
completion (terminated, not an infraction; route-conditioned only) or at the horizon
(truncated). `info` reports the distance travelled (m, sum of planar displacements), route
completion, the ending, the pose, the applied steering, how many steps the outside-lane and
wrong-lane criteria were active and the distance at the first kerb contact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cache
from typing import ClassVar

import gymnasium as gym
import numpy as np

from d2bc.envs.driving.bev import PALETTES, BEVConfig, BEVRenderer, TownRaster
from d2bc.envs.driving.infractions import CONTROL_HZ, InfractionConfig, InfractionMonitor
from d2bc.envs.driving.routes import Route, advance, ahead_of, random_route
from d2bc.envs.driving.town import Town
from d2bc.envs.driving.vehicle import VehicleParams, VehicleState, step_vehicle
from d2bc.errors import D2BCError

TESTBEDS = ("carla", "legacy")
# What a testbed's name stands for changed: results of another revision are never mixed in
# (the evaluation fingerprint names it). carla r2: UE4's default steering curve, the state at
# the vehicle centre with the rear axle integrated behind it (r1: the d2bc 0.2 curve, the rear
# axle as the centre); legacy is d2bc 0.1's testbed, unchanged.
TESTBED_REVISIONS = {"carla": 2, "legacy": 1}


def testbed_label(testbed: str) -> str:
    revision = TESTBED_REVISIONS[testbed]
    return testbed if revision == 1 else f"{testbed}-r{revision}"


__all__ = ["CONTROL_HZ", "DrivingConfig", "DrivingEnv", "InfractionConfig", "load_town"]


@dataclass(frozen=True)
class DrivingConfig:
    town: str = "Town01"
    route_conditioned: bool = True
    bev: BEVConfig = field(default_factory=BEVConfig)
    # The paper's 3,000 steps (stated for the route-conditioned protocol; route-free uses it
    # too, this project's choice: the authors' evaluation timeout was 1,200 s = 12,000 steps,
    # an option through the experiment preset's `horizon`).
    horizon: int = 3000
    infractions: InfractionConfig = field(default_factory=InfractionConfig)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    random_route_length: tuple[float, float] = (300.0, 1500.0)  # this project's choice
    route_ahead_m: float = 60.0  # how much of the route is drawn (this project's choice)
    # The route-conditioned protocol draws the route in the view; False keeps its routes,
    # checks and scoring without drawing it (a route-free policy driven by commands).
    show_route: bool = True
    data_dir: str | None = None

    def with_testbed(self, testbed: str, termination: str | None = None) -> DrivingConfig:
        """`carla` (the defaults: Roach's criteria, CARLA's steering response) or `legacy`
        (d2bc 0.1: the wheel rule, instant steering, no collision check); `termination` picks
        the variant (`paper` | `authors`)."""
        if testbed not in TESTBEDS:
            raise D2BCError(f"testbed {testbed!r} is unknown: expected one of {TESTBEDS}")
        inf, vehicle = self.infractions, self.vehicle
        if testbed == "legacy":
            inf, vehicle = replace(inf, lane_rule="wheel", collision=False), VehicleParams.instant()
        if termination is not None:
            inf = replace(inf, termination=termination)
        return replace(self, infractions=inf, vehicle=vehicle)

    def for_route_free(self) -> DrivingConfig:
        return replace(
            self,
            route_conditioned=False,
            infractions=replace(self.infractions, route_deviation_m=None, wrong_lane_relaxed=True),
        )


def env_id(town: str, route_conditioned: bool, palette: str = "paper") -> str:
    """The environment id recorded with a store and every policy trained on it: another
    palette is another observation, so it is part of the id (paper's palette: no suffix)."""
    variant = "Route" if route_conditioned else "RouteFree"
    suffix = "" if palette == "paper" else f"-{palette}"
    return f"d2bc/BEVDriving-{town}-{variant}{suffix}-v0"


def palette_of(environment: str | None) -> str:
    """The BEV palette of a driving environment id (`env_id`)."""
    for palette in PALETTES:
        if palette != "paper" and f"-{palette}-v0" in (environment or ""):
            return palette
    return "paper"


@cache
def load_town(name: str, data_dir: str | None = None) -> tuple[Town, TownRaster]:
    """Towns and rasters are immutable: build each once per process."""
    town = Town(name, data_dir=data_dir)
    return town, TownRaster(town)


@cache
def display_raster(name: str, data_dir: str | None, ppm: float) -> TownRaster:
    """The raster a BEV is cropped from: below 5 px/m one drawn at the view's own scale, so
    that lane boundaries stay unbroken lines instead of nearest-neighbour aliasing."""
    town, raster = load_town(name, data_dir)
    return raster if ppm >= raster.ppm else TownRaster(town, ppm=ppm)


class DrivingEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self, config: DrivingConfig = DrivingConfig(), render_mode: str | None = None
    ) -> None:
        self.config = config
        self.render_mode = render_mode
        self.town, self.raster = load_town(config.town, config.data_dir)
        self.renderer = BEVRenderer(
            display_raster(config.town, config.data_dir, config.bev.ppm), config.bev
        )
        s = config.bev.size
        self.observation_space = gym.spaces.Box(0, 255, (s, s, 3), np.uint8)
        self.action_space = gym.spaces.Box(
            np.array([-1.0, 0.0], np.float32), np.array([1.0, 1.0], np.float32), dtype=np.float32
        )
        self.route: Route | None = None
        self.state = VehicleState(0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """options: {"route": Route} to drive a given route, or {"start": (x, y, yaw)} for a
        route-free start; otherwise a seeded random route.
        """
        super().reset(seed=seed)
        options = options or {}
        self.route = options.get("route")
        start = options.get("start")
        if self.route is None and start is None:
            lo, hi = self.config.random_route_length
            self.route = random_route(self.town, self.np_random, lo, hi)
        if start is None:
            assert self.route is not None
            start = (*self.route.xy[0], self.route.yaw[0])
        self.state = VehicleState(float(start[0]), float(start[1]), float(start[2]), 0.0)
        self.monitor = InfractionMonitor(
            self.town, self.raster, self.config.infractions, self.config.vehicle, self.state
        )
        self.steps = 0
        self.distance = 0.0
        self.kerb_distance: float | None = None  # distance at the first kerb contact
        self.paper_end: dict | None = None  # where the paper variant would have ended it
        self.route_index = 0
        self.trajectory = [(self.state.x, self.state.y)]
        return self._observation(), self._info(None)

    def step(self, action):
        steer, throttle = (float(a) for a in np.asarray(action, np.float64).reshape(-1)[:2])
        previous = self.state
        self.state = step_vehicle(previous, steer, throttle, 0.0, self.config.vehicle)
        self.steps += 1
        moved = math.hypot(self.state.x - previous.x, self.state.y - previous.y)
        self.distance += moved
        self.trajectory.append((self.state.x, self.state.y))
        ending = self._check_ending()
        if self.kerb_distance is None and self.monitor.counts["kerb_contact"]:
            self.kerb_distance = self.distance
        if self.paper_end is None and self.monitor.paper_ending is not None:
            self.paper_end = {"ending": self.monitor.paper_ending, "steps": self.steps,
                              "distance": self.distance, "route_completion":
                              self._route_completion(), "x": self.state.x, "y": self.state.y}  # fmt: skip
        terminated = ending not in (None, "horizon")
        truncated = ending == "horizon"
        return self._observation(), moved, terminated, truncated, self._info(ending)

    # ------------------------------------------------------------------ checks
    def _check_ending(self) -> str | None:
        cfg, st = self.config, self.state
        lateral = None
        if self.route is not None:
            self.route_index = advance(self.route, self.route_index, st.x, st.y)
            # Lateral distance to the route point, across the route's heading there.
            rx, ry = self.route.xy[self.route_index]
            ryaw = self.route.yaw[self.route_index]
            lateral = abs(-math.sin(ryaw) * (st.x - rx) + math.cos(ryaw) * (st.y - ry))
        ending = self.monitor.check(st, lateral if cfg.route_conditioned else None)
        if ending is not None:
            return ending
        # Route-free driving goes on past the end of the route it was started on.
        if (
            self.route is not None
            and cfg.route_conditioned
            and self.route_index >= len(self.route.xy) - 2
        ):
            return "route_completed"
        if self.steps >= cfg.horizon:
            return "horizon"
        return None

    # ------------------------------------------------------------------ outputs
    def _route_ahead(self) -> np.ndarray | None:
        if not (self.config.route_conditioned and self.config.show_route) or self.route is None:
            return None
        return ahead_of(self.route, self.route_index, self.config.route_ahead_m)

    def _observation(self) -> np.ndarray:
        st = self.state
        return self.renderer.render(st.x, st.y, st.yaw, self._route_ahead())

    def _route_completion(self) -> float:
        if self.route is None or self.route.length <= 0:
            return 0.0
        return float(self.route.cumulative[self.route_index] / self.route.length)

    def _info(self, ending: str | None) -> dict:
        st = self.state
        completion = self._route_completion()
        return {
            "distance": self.distance,
            "route_completion": completion,
            "horizon_completion": self.steps / self.config.horizon,
            "ending": ending,
            "infraction": ending if ending not in (None, "horizon", "route_completed") else None,
            "x": st.x,
            "y": st.y,
            "yaw": st.yaw,
            "speed": st.speed,
            "steer": st.steer,
            "steps": self.steps,
            "outside_lane_steps": self.monitor.counts["outside_lane"],
            "wrong_lane_steps": self.monitor.counts["wrong_lane"],
            # The distance had the kerb ended the episode (`collision_at="kerb"`): the same
            # rollout up to its first kerb contact.
            "kerb_distance": self.distance if self.kerb_distance is None else self.kerb_distance,
            # None until a criterion fires that the paper variant ends on (`paper_ending`).
            "paper_end": self.paper_end,
        }

    def render(self):
        return self._observation()
