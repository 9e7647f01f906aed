"""What ends a driving episode: the criteria of the CARLA environment the paper was measured in.

The authors' CARLA code is built on Roach's `carla_gym` (zhejz/carla-roach); the criteria here
follow it, computed from the `carla.Map` itself:

- outside lane (Roach `OutsideRouteLane._is_outside_driving_lanes`, the Leaderboard's
  `OutsideRouteLanesTest` has the same allowance): the vehicle *centre* is farther than
  lane_width / 2 + 1.3 m from the nearest Driving (or Parking) lane centre
  (`Map.get_waypoint(..., project_to_road=True)`), on roads and in junctions alike;
- wrong lane (Roach `_is_at_wrong_lane`): never inside a junction; on a change of road or lane,
  just after a junction when the vehicle heads more than 120 deg from the lane, elsewhere it
  toggles when the lane direction jumps by >= 150 deg (crossing the centre line and back);
- route deviation (the authors' terminal `valeo_no_det_px.py`, from Roach): lateral distance to
  the route above an adaptive threshold, max(3.5 m, last step's distance), or that distance
  + 0.5 m after a jump of more than 0.8 m;
- blocked (Roach `Blocked`): below 0.1 m/s for 90 s;
- collision: CARLA's collision sensor has no counterpart without a server; the proxy is the
  body (corners and edge midpoints) reaching past a line parallel to the driving lanes:
  `collision_at="roadside"` (default) past the OpenDRIVE shoulder + sidewalk (+ border) width
  of the town (4.3 m in Town01 and Town02), where kerbside buildings, walls and fences stand;
  `"kerb"` past the shoulder alone (0.3 m), where the raised sidewalk begins. Roach's
  `CollisionTest` registers every collision-sensor event with intensity above its threshold
  of 0, `static.sidewalk` included, and the authors' terminal ends on any collision, so their
  rollouts probably ended at the kerb; unverified: whether the MKZ chassis registers a kerb
  contact in CARLA 0.9.10 (its wheels climb kerbs). Every episode records the distance at its
  first kerb contact (`kerb_distance`) whichever proxy ends it, so both are reported from one
  rollout. Left out: poles, trees, signs and hydrants on the sidewalk; other vehicles (none).

Two termination variants, since the paper's text and the authors' code disagree:
`paper` (Sec. 5.3-5.5: a rollout ends at an infraction; every criterion above terminates) and
`authors` (their terminal file: blocked, collision, route deviation for the route-conditioned
protocol, timeout; outside-lane and wrong-lane are recorded but end nothing).
The paper's route-free protocol "relaxes the wrong-lane rule to allow wider turns" without a
definition; here (`wrong_lane_relaxed`, this project's choice) a wrong lane entered on leaving a
junction is forgiven if the vehicle is back in its lane within `relaxed_steps` (2 s, also this
project's choice; `relaxed_steps=0` is the strict rule, `wrong_lane=False` no rule at all),
while crossing the centre line anywhere else still ends the episode at once.
The earlier rule (`lane_rule="wheel"`: a wheel more than 0.25 m outside the driving lanes)
stays as an option.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from d2bc.envs.driving.bev import TownRaster
from d2bc.envs.driving.town import Town
from d2bc.envs.driving.vehicle import VehicleParams, VehicleState, body_outline, footprint
from d2bc.errors import D2BCError

TERMINATIONS = ("paper", "authors")
LANE_RULES = ("roach", "wheel")
COLLISION_LINES = ("roadside", "kerb")
CONTROL_HZ = 10.0


@dataclass(frozen=True)
class InfractionConfig:
    """Which criteria are checked and which of them end an episode (per protocol)."""

    termination: str = "paper"  # paper | authors
    lane_rule: str = "roach"  # roach (vehicle centre) | wheel (legacy)
    allowed_out_distance_m: float = 1.3  # roach: beyond lane_width / 2
    wheel_tolerance_m: float = 0.25  # wheel: one raster pixel at 5 px/m, plus rounding
    max_vehicle_angle_deg: float = 120.0
    max_waypoint_angle_deg: float = 150.0
    wrong_lane: bool = True
    wrong_lane_relaxed: bool = False
    relaxed_steps: int = 20  # 2 s back into the lane after a junction, when relaxed
    route_deviation_m: float | None = 3.5  # None: not checked (route-free)
    collision: bool = True
    collision_at: str = "roadside"  # roadside (buildings, 4.3 m out) | kerb (0.3 m out)
    blocked_seconds: float = 90.0
    blocked_speed: float = 0.1

    def __post_init__(self) -> None:
        if self.termination not in TERMINATIONS:
            raise D2BCError(
                f"infractions.termination = {self.termination!r} is invalid: expected one of {TERMINATIONS}"
            )
        if self.collision_at not in COLLISION_LINES:
            raise D2BCError(
                f"infractions.collision_at = {self.collision_at!r} is invalid: expected one of "
                f"{COLLISION_LINES}"
            )
        if self.lane_rule not in LANE_RULES:
            raise D2BCError(
                f"infractions.lane_rule = {self.lane_rule!r} is invalid: expected one of {LANE_RULES}"
            )

    def terminates(self, criterion: str) -> bool:
        if self.termination == "authors":
            return criterion in ("blocked", "collision", "route_deviation")
        return True


def _carla():
    import carla

    return carla


def _angle_deg(a: float) -> float:
    """Cast to [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


class LaneCriteria:
    """Roach's outside-lane and wrong-lane state machine for one episode."""

    def __init__(self, town: Town, config: InfractionConfig, x: float, y: float) -> None:
        self.carla = _carla()
        self.map, self.config = town.map, config
        self.has_parking = town.has_parking
        self.previous = self._waypoint(x, y)
        self.last_lane: tuple[int, int] | None = None
        self.wrong_lane = False
        self.wrong_since_junction = False  # the wrong lane began on leaving a junction

    def _waypoint(self, x: float, y: float, lane_type=None):
        c = self.carla
        return self.map.get_waypoint(
            c.Location(float(x), float(y), 0.0),
            project_to_road=True,
            lane_type=lane_type or c.LaneType.Driving,
        )

    def outside_lane(self, x: float, y: float, driving) -> bool:
        """Centre farther than lane_width / 2 + allowed_out from the nearest lane centre."""
        loc = driving.transform.location
        distance, width = math.hypot(x - loc.x, y - loc.y), driving.lane_width
        if self.has_parking:
            parking = self._waypoint(x, y, self.carla.LaneType.Parking)
            if parking is not None:
                ploc = parking.transform.location
                pd = math.hypot(x - ploc.x, y - ploc.y)
                if distance >= pd:
                    distance, width = pd, parking.lane_width
        return distance > width / 2 + self.config.allowed_out_distance_m

    def tick(self, state: VehicleState) -> tuple[bool, bool]:
        """(outside lane, wrong lane) after this step."""
        wp = self._waypoint(state.x, state.y)
        outside = self.outside_lane(state.x, state.y, wp)
        lane = (wp.road_id, wp.lane_id)
        cfg = self.config
        if wp.is_junction:
            self.wrong_lane = self.wrong_since_junction = False
        elif lane != self.last_lane:
            if self.previous.is_junction:
                angle = _angle_deg(wp.transform.rotation.yaw - math.degrees(state.yaw))
                self.wrong_lane = abs(angle) > cfg.max_vehicle_angle_deg
                self.wrong_since_junction = self.wrong_lane
            else:
                jump = _angle_deg(wp.transform.rotation.yaw - self.previous.transform.rotation.yaw)
                if abs(jump) >= cfg.max_waypoint_angle_deg:
                    self.wrong_lane = not self.wrong_lane
                    if not self.wrong_lane:
                        self.wrong_since_junction = False
                else:
                    self.wrong_lane = self.wrong_since_junction = False
        self.last_lane, self.previous = lane, wp
        return outside, self.wrong_lane


class RouteLateral:
    """The authors' lateral-distance termination, with its adaptive threshold."""

    def __init__(self, minimum: float) -> None:
        self.minimum = minimum
        self.last = 0.0

    def deviated(self, lateral: float) -> bool:
        # A jump of more than 0.8 m (the route switched lanes) resets the threshold above it.
        jumped = lateral - self.last > 0.8
        threshold = lateral + 0.5 if jumped else max(self.minimum, self.last)
        self.last = lateral
        return lateral > threshold + 1e-2


class InfractionMonitor:
    """Checks one episode step by step; `check` returns the criterion that ends it, if any."""

    def __init__(
        self,
        town: Town,
        raster: TownRaster,
        config: InfractionConfig,
        vehicle: VehicleParams,
        state: VehicleState,
    ) -> None:
        self.town, self.raster, self.config, self.vehicle = town, raster, config, vehicle
        self.lanes = (
            LaneCriteria(town, config, state.x, state.y) if config.lane_rule == "roach" else None
        )
        self.lateral = (
            RouteLateral(config.route_deviation_m) if config.route_deviation_m is not None else None
        )
        self.slow_steps = 0
        self.wrong_lane_steps = 0
        # Steps each criterion was active, whether or not it ended the episode.
        self.counts = {"outside_lane": 0, "wrong_lane": 0, "kerb_contact": 0}
        # The first criterion the `paper` variant would have ended the episode on (every
        # criterion ends it there), whichever variant runs: the criteria's state does not
        # depend on the variant, so the rollout is the paper variant's up to that step.
        self.paper_ending: str | None = None

    def check(self, state: VehicleState, route_lateral: float | None) -> str | None:
        cfg = self.config
        ended: list[str] = []
        if cfg.collision:
            body = np.array(body_outline(state, self.vehicle))
            outside = float(self.raster.distance_outside(body).max())
            if outside > self.town.kerb_width:
                self.counts["kerb_contact"] += 1
            line = self.town.kerb_width if cfg.collision_at == "kerb" else self.town.roadside_width
            if outside > line:
                ended.append("collision")
        if self.lanes is not None:
            outside, wrong = self.lanes.tick(state)
            if outside:
                self.counts["outside_lane"] += 1
                ended.append("outside_lane")
        else:
            wheels = np.array(footprint(state, self.vehicle))
            outside = self.raster.distance_outside(wheels).max() > cfg.wheel_tolerance_m
            wrong = self._against_lane_legacy(state)
            if outside:
                self.counts["outside_lane"] += 1
                ended.append("off_road")
        if cfg.wrong_lane and wrong:
            self.counts["wrong_lane"] += 1
            self.wrong_lane_steps += 1
            forgiving = cfg.wrong_lane_relaxed and (
                self.lanes is None or self.lanes.wrong_since_junction
            )
            if not forgiving or self.wrong_lane_steps > cfg.relaxed_steps:
                ended.append("wrong_lane")
        else:
            self.wrong_lane_steps = 0
        lateral = self.lateral
        if lateral is not None and route_lateral is not None and lateral.deviated(route_lateral):
            ended.append("route_deviation")
        self.slow_steps = self.slow_steps + 1 if state.speed < cfg.blocked_speed else 0
        if self.slow_steps >= cfg.blocked_seconds * CONTROL_HZ:
            ended.append("blocked")
        if ended and self.paper_ending is None:
            self.paper_ending = ended[0]
        for criterion in ended:
            if cfg.terminates(criterion):
                return criterion
        return None

    def _against_lane_legacy(self, state: VehicleState) -> bool:
        """The earlier rule: outside junctions, against the lane sample under the vehicle."""
        node = self.town.nearest_sample(state.x, state.y)
        if self.town.lanes.junction[node]:
            return False
        return math.cos(self.town.lanes.yaw[node] - state.yaw) < 0.0
