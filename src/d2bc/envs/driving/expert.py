"""The PID route follower that produced the paper's demonstrations (SPEC section 4).

Target speed 6 m/s (x0.75 in turns); longitudinal PID 0.5 / 0.025 / 0.1 on the speed error
(m/s); lateral PID 0.75 / 0.05 / 0.0 on the heading angle (radians) to a route point about
5 m ahead, 7.5 m when a turn is coming; dt = 0.1 s. Output: steer in [-1, 1], throttle [0, 1].
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from d2bc.envs.driving.vehicle import VehicleState


@dataclass(frozen=True)
class ExpertConfig:
    # SPEC 4 (the authors' code): speeds, look-aheads, PID gains, dt.
    target_speed: float = 6.0
    turn_speed_factor: float = 0.75
    lookahead: float = 5.0
    turn_lookahead: float = 7.5  # just before a turn
    in_turn_lookahead: float = 5.0  # inside a turn
    longitudinal: tuple[float, float, float] = (0.5, 0.025, 0.1)
    lateral: tuple[float, float, float] = (0.75, 0.05, 0.0)
    dt: float = 0.1
    # This project's choices: SPEC says "just before a turn" without saying when a turn is
    # coming, nor where the target is aimed from.
    aim_offset: float = 0.0  # metres ahead of the vehicle centre from which the target is aimed
    turn_window_m: float = 12.0  # a turn is "coming" when the route turns within this distance
    turn_angle_deg: float = 20.0  # ... by more than this heading change


class PID:
    def __init__(self, gains: tuple[float, float, float], dt: float, window: int = 10) -> None:
        self.kp, self.ki, self.kd = gains
        self.dt = dt
        self.errors: deque[float] = deque(maxlen=window)

    def __call__(self, error: float) -> float:
        self.errors.append(error)
        derivative = (self.errors[-1] - self.errors[-2]) / self.dt if len(self.errors) > 1 else 0.0
        integral = sum(self.errors) * self.dt
        return self.kp * error + self.ki * integral + self.kd * derivative


class PIDExpert:
    """Follows a dense route polyline; call `reset()` at each episode start."""

    def __init__(self, route_xy: np.ndarray, config: ExpertConfig = ExpertConfig()) -> None:
        self.route = np.asarray(route_xy, np.float64)
        steps = np.hypot(*np.diff(self.route, axis=0).T)
        self.cumulative = np.concatenate([[0.0], np.cumsum(steps)])
        heading = np.arctan2(*np.diff(self.route, axis=0).T[::-1])
        self.heading = np.concatenate([heading, heading[-1:]])
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.progress = 0  # index of the nearest route point, only moves forward
        self.speed_pid = PID(self.config.longitudinal, self.config.dt)
        self.steer_pid = PID(self.config.lateral, self.config.dt)

    def _advance(self, x: float, y: float) -> None:
        window = self.route[self.progress : self.progress + 60]
        self.progress += int(np.argmin(np.hypot(*(window - (x, y)).T)))

    def distance_to_turn(self) -> float | None:
        """Distance along the route to where its heading first departs from the current
        heading by more than `turn_angle_deg`, if that happens within `turn_window_m`.
        """
        c = self.config
        s0 = self.cumulative[self.progress]
        end = int(np.searchsorted(self.cumulative, s0 + c.turn_window_m))
        seg = self.heading[self.progress : max(end, self.progress + 1)]
        change = np.abs(np.angle(np.exp(1j * (seg - seg[0]))))
        turning = np.nonzero(change > math.radians(c.turn_angle_deg))[0]
        if not turning.size:
            return None
        return float(self.cumulative[self.progress + turning[0]] - s0)

    def act(self, state: VehicleState) -> np.ndarray:
        c = self.config
        ax = state.x + c.aim_offset * math.cos(state.yaw)
        ay = state.y + c.aim_offset * math.sin(state.yaw)
        self._advance(ax, ay)
        to_turn = self.distance_to_turn()
        # The longer look-ahead applies just before a turn; inside it the usual one.
        approaching = to_turn is not None and to_turn > c.lookahead / 2
        if to_turn is None:
            lookahead = c.lookahead
        else:
            lookahead = c.turn_lookahead if approaching else c.in_turn_lookahead
        s_target = self.cumulative[self.progress] + lookahead
        target = self.route[
            min(int(np.searchsorted(self.cumulative, s_target)), len(self.route) - 1)
        ]
        angle = math.atan2(target[1] - ay, target[0] - ax) - state.yaw
        angle = math.atan2(math.sin(angle), math.cos(angle))
        steer = float(np.clip(self.steer_pid(angle), -1.0, 1.0))
        speed = c.target_speed * (c.turn_speed_factor if to_turn is not None else 1.0)
        throttle = float(np.clip(self.speed_pid(speed - state.speed), 0.0, 1.0))
        return np.array([steer, throttle], np.float32)

    @property
    def finished(self) -> bool:
        return self.cumulative[-1] - self.cumulative[self.progress] < 2.0
