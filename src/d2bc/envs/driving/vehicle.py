"""A deterministic kinematic bicycle model of CARLA's Lincoln MKZ, stepped at 10 Hz.

A control (steer in [-1, 1], throttle in [0, 1]) is held for one 0.1 s step and integrated in
`substeps` physics sub-steps, as CARLA does (`max_substep_delta_time` 0.01 s by default). Every
number below comes from a source; `VehicleParams.instant()` is the earlier model (wheels turn
to the commanded angle at once, no speed or friction limit), kept as an option.

Steering (what CARLA 0.9's UE4/PhysX vehicle does with `VehicleControl.steer`):
- input rate: the applied steering input moves toward the command at most 2.5 /s while its
  magnitude grows and 5.0 /s while it returns toward or across zero (UE4
  `UWheeledVehicleMovementComponent`: `SteeringInputRate.RiseRate = 2.5`, `FallRate = 5.0`,
  applied by `FVehicleInputRate::InterpInputValue`); throttle likewise 6.0 / 10.0 /s;
- speed-dependent maximum: the command is scaled by the steering curve, maximum steer vs
  forward speed in km/h, (0, 1.0), (20, 0.9), (60, 0.8), (120, 0.7): the default of UE4's
  `UWheeledVehicleMovementComponent4W` (PhysXVehicles plugin,
  `Source/PhysXVehicles/Private/WheeledVehicleMovementComponent4W.cpp`, constructor, the
  "Init steering speed curve" block, lines 62-67 of the UE 4.17-4.24 file), passed to PhysX
  as `SpeedSteerLookup` with keys in km/h. CARLA's car blueprints are binary assets; whether
  the MKZ's overrides it is unverified without a server (`VehiclePhysicsControl.steering_curve`
  reads it there). d2bc 0.1-0.2 used (0, 1.0), (40, 0.7), (120, 0.6), cited to the same
  component but not its numbers: `STEERING_CURVE_D2BC_01` keeps them as an option;
- wheel angle = 70 deg x input (CARLA `WheelPhysicsControl.max_steer_angle` default 70).
Tyres: the path curvature is capped so that the lateral acceleration v^2 kappa never exceeds
mu g, with mu = 1.0489 (CommonRoad vehicle models' tyre set, `p_dy1`); CARLA's own
`tire_friction` (3.5) is a PhysX multiplier, not a friction coefficient.
Body: CARLA `vehicle.lincoln.mkz2017` bounding box, extent 2.4508 x 1.0641 m (4.90 x 2.13 m).
Wheelbase 2.85 m: the 2017 Lincoln MKZ's published specification, 112.2 in (2,850 mm). CARLA
exposes no wheelbase (carla-simulator/carla issues #135, #1417, #9323: it follows from the
wheel bones of each mesh, readable only from a server as `WheelPhysicsControl.position`).
Reference point: the state's (x, y) is the vehicle's centre, as a CARLA actor's location is
its origin (the MKZ's bounding box is centred on it), and the BEV, the lane checks and the
collision proxy all use that point. The single-track model moves the rear axle, taken
`rear_axle_m` behind the centre (half the wheelbase: the axles are assumed symmetric about the
centre, which the server would confirm); `VehicleParams.instant()`, the d2bc 0.1 testbed,
keeps 0 (the rear axle taken as the centre).
Longitudinal, this project's choice (CARLA's engine, gearbox and tyre model need a server;
these are round numbers for a mid-size sedan that let the expert's PID hold 6 m/s as in the
authors' recordings): acceleration = 3.5 m/s^2 x throttle; resistance 0.35 m/s^2 rolling +
0.012 v^2 drag, plus 1.0 m/s^2 engine braking when the throttle is released; `brake` adds up to
8 m/s^2. The speed never goes negative (no reverse). Positive steer turns right, as in CARLA.
Track 1.6 m (the wheel footprint of the legacy `wheel` lane rule only): this project's choice,
a mid-size sedan's track, not read from CARLA's mesh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from itertools import pairwise

KMH = 3.6  # km/h per m/s
# (forward speed km/h, share of full steer): UE4's default (see above) and d2bc 0.1-0.2's.
STEERING_CURVE_UE4 = ((0.0, 1.0), (20.0, 0.9), (60.0, 0.8), (120.0, 0.7))
STEERING_CURVE_D2BC_01 = ((0.0, 1.0), (40.0, 0.7), (120.0, 0.6))


@dataclass(frozen=True)
class VehicleParams:
    wheelbase: float = 2.85
    max_steer_deg: float = 70.0
    steer_rise_rate: float = 2.5  # input units per second, magnitude growing
    steer_fall_rate: float = 5.0  # input units per second, toward or across zero
    throttle_rise_rate: float = 6.0
    throttle_fall_rate: float = 10.0
    # (forward speed km/h, fraction of full steer available); linear between keys, flat beyond.
    steering_curve: tuple[tuple[float, float], ...] = STEERING_CURVE_UE4
    rear_axle_m: float | None = None  # centre -> rear axle; None: wheelbase / 2
    friction: float = 1.0489  # tyre-road mu; lateral acceleration <= mu g
    gravity: float = 9.81
    substeps: int = 10
    max_accel: float = 3.5
    rolling: float = 0.35
    drag: float = 0.012
    engine_brake: float = 1.0
    max_brake: float = 8.0
    length: float = 4.9016  # body (CARLA bounding box)
    width: float = 2.1283
    track: float = 1.6  # distance between left and right wheels
    dt: float = 0.1

    @property
    def rear_axle(self) -> float:
        return self.wheelbase / 2 if self.rear_axle_m is None else self.rear_axle_m

    @classmethod
    def instant(cls) -> VehicleParams:
        """The earlier model: the commanded wheel angle at once, at any speed, no tyre limit,
        the rear axle as the reference point."""
        inf = math.inf
        return replace(
            cls(),
            steer_rise_rate=inf,
            steer_fall_rate=inf,
            throttle_rise_rate=inf,
            throttle_fall_rate=inf,
            steering_curve=((0.0, 1.0),),
            rear_axle_m=0.0,
            friction=inf,
            substeps=1,
            length=4.6,
            width=1.9,
        )


@dataclass
class VehicleState:
    x: float
    y: float
    yaw: float  # radians, CARLA convention (clockwise seen from above, y south)
    speed: float = 0.0
    steer: float = 0.0  # the steering input the wheels currently follow (after rate limiting)
    throttle: float = 0.0


def rate_limited(current: float, target: float, rise: float, fall: float, dt: float) -> float:
    """UE4's `FVehicleInputRate::InterpInputValue`: rise rate while the magnitude grows (or from
    zero), fall rate toward or across zero."""
    delta = target - current
    rising = ((delta > 0) == (current > 0)) or (delta != 0 and current == 0)
    limit = (rise if rising else fall) * dt
    return current + min(max(delta, -limit), limit)


def steering_scale(speed: float, curve: tuple[tuple[float, float], ...]) -> float:
    """The steering curve at `speed` (m/s): linear between keys (km/h), flat beyond them."""
    kmh = abs(speed) * KMH
    if kmh <= curve[0][0]:
        return curve[0][1]
    for (x0, y0), (x1, y1) in pairwise(curve):
        if kmh <= x1:
            return y0 + (y1 - y0) * (kmh - x0) / (x1 - x0)
    return curve[-1][1]


def step_vehicle(
    state: VehicleState,
    steer: float,
    throttle: float,
    brake: float = 0.0,
    p: VehicleParams = VehicleParams(),
) -> VehicleState:
    """One control step of dt in `p.substeps` semi-implicit Euler sub-steps (speed first, then
    the pose with the new speed). The rear axle is integrated; the state stays the centre."""
    steer = min(max(steer, -1.0), 1.0)
    throttle = min(max(throttle, 0.0), 1.0)
    brake = min(max(brake, 0.0), 1.0)
    h = p.dt / p.substeps
    rear = p.rear_axle
    x, y, yaw, v, s_in, t_in = (
        state.x - rear * math.cos(state.yaw), state.y - rear * math.sin(state.yaw),
        state.yaw, state.speed, state.steer, state.throttle,
    )  # fmt: skip
    max_wheel = math.radians(p.max_steer_deg)
    lateral_limit = p.friction * p.gravity
    for _ in range(p.substeps):
        target = steer * steering_scale(v, p.steering_curve)
        s_in = rate_limited(s_in, target, p.steer_rise_rate, p.steer_fall_rate, h)
        t_in = rate_limited(t_in, throttle, p.throttle_rise_rate, p.throttle_fall_rate, h)
        resistance = p.rolling + p.drag * v * v + p.engine_brake * (1.0 - t_in) if v > 0 else 0.0
        v = max(0.0, v + (p.max_accel * t_in - resistance - p.max_brake * brake) * h)
        curvature = math.tan(max_wheel * s_in) / p.wheelbase
        if v > 0 and v * v * abs(curvature) > lateral_limit:
            curvature = math.copysign(lateral_limit / (v * v), curvature)
        new_yaw = yaw + v * curvature * h
        mid = 0.5 * (yaw + new_yaw)
        x, y, yaw = x + v * math.cos(mid) * h, y + v * math.sin(mid) * h, new_yaw
    return VehicleState(x + rear * math.cos(yaw), y + rear * math.sin(yaw), yaw, v, s_in, t_in)


def footprint(state: VehicleState, p: VehicleParams = VehicleParams()) -> list[tuple[float, float]]:
    """Where the four wheels touch the ground (world metres): the legacy `wheel` lane rule's
    footprint. The body overhangs it, as real cars overhang kerbs in tight turns.
    """
    return _rectangle(state, p.wheelbase / 2, p.track / 2)


def body_outline(
    state: VehicleState, p: VehicleParams = VehicleParams()
) -> list[tuple[float, float]]:
    """The body's four corners and four edge midpoints (world metres)."""
    hl, hw = p.length / 2, p.width / 2
    return _rectangle(state, hl, hw) + _points(state, ((hl, 0), (0, -hw), (-hl, 0), (0, hw)))


def _rectangle(state: VehicleState, hl: float, hw: float) -> list[tuple[float, float]]:
    return _points(state, ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw)))


def _points(state: VehicleState, offsets) -> list[tuple[float, float]]:
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    return [(state.x + c * dx - s * dy, state.y + s * dx + c * dy) for dx, dy in offsets]
