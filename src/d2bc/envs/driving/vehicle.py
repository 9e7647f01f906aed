"""A deterministic kinematic bicycle model of a passenger car, stepped at 10 Hz.

Parameters (documented, roughly a mid-size sedan such as CARLA's Lincoln MKZ):
wheelbase 2.85 m; maximum front-wheel angle 70 deg at steer = +-1 (CARLA's default for its cars) (positive steers right, as
in CARLA); acceleration = 3.5 m/s^2 x throttle; resistance = 0.35 m/s^2 rolling + 0.012 v^2
aerodynamic drag, plus 1.0 m/s^2 engine braking when the throttle is released; `brake` in
[0, 1] adds up to 8 m/s^2 of deceleration. The speed never goes negative (no reverse).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class VehicleParams:
    wheelbase: float = 2.85
    max_steer_deg: float = 70.0
    max_accel: float = 3.5
    rolling: float = 0.35
    drag: float = 0.012
    engine_brake: float = 1.0
    max_brake: float = 8.0
    length: float = 4.6
    width: float = 1.9
    track: float = 1.6  # distance between left and right wheels
    dt: float = 0.1


@dataclass
class VehicleState:
    x: float
    y: float
    yaw: float  # radians, CARLA convention (clockwise seen from above, y south)
    speed: float = 0.0


def step_vehicle(
    state: VehicleState,
    steer: float,
    throttle: float,
    brake: float = 0.0,
    p: VehicleParams = VehicleParams(),
) -> VehicleState:
    """One semi-implicit Euler step of dt: speed first, then pose with the new speed."""
    steer = min(max(steer, -1.0), 1.0)
    throttle = min(max(throttle, 0.0), 1.0)
    brake = min(max(brake, 0.0), 1.0)
    v = state.speed
    resistance = p.rolling + p.drag * v * v + p.engine_brake * (1.0 - throttle) if v > 0 else 0.0
    accel = p.max_accel * throttle - resistance - p.max_brake * brake
    v = max(0.0, v + accel * p.dt)
    delta = math.radians(p.max_steer_deg) * steer
    yaw = state.yaw + v / p.wheelbase * math.tan(delta) * p.dt
    yaw_mid = 0.5 * (state.yaw + yaw)
    return VehicleState(
        state.x + v * math.cos(yaw_mid) * p.dt, state.y + v * math.sin(yaw_mid) * p.dt, yaw, v
    )


def footprint(state: VehicleState, p: VehicleParams = VehicleParams()) -> list[tuple[float, float]]:
    """Where the four wheels touch the ground (world metres): the footprint that must stay on
    the driving lanes. The body overhangs it, as real cars overhang kerbs in tight turns.
    """
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    hl, hw = p.wheelbase / 2, p.track / 2
    return [
        (state.x + c * dx - s * dy, state.y + s * dx + c * dy)
        for dx, dy in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))
    ]
