"""The hand-written vehicle step against CommonRoad's kinematic single-track model (the oracle).

d2bc integrates its own kinematic bicycle (10 sub-steps a control, rate-limited steering,
speed-dependent steer, friction cap) because it is 20x cheaper per step than calling the
library; CommonRoad's `vehicle_dynamics_ks` (reference point: the rear axle, which ours moves
under its centre-referenced state) checks that
the integration is the same motion for the same wheel angle and speed histories.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from d2bc.envs.driving.vehicle import VehicleParams, VehicleState, step_vehicle

vehiclemodels = pytest.importorskip("vehiclemodels")


def _commonroad_params(p: VehicleParams):
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2

    cr = parameters_vehicle2()
    cr.a = cr.b = p.wheelbase / 2
    limit = math.radians(p.max_steer_deg)
    cr.steering.min, cr.steering.max = -limit, limit
    cr.steering.v_min, cr.steering.v_max = -1e9, 1e9  # CARLA's rate limit is applied upstream
    return cr


def test_slalom_matches_commonroad_kinematic_single_track():
    from vehiclemodels.vehicle_dynamics_ks import vehicle_dynamics_ks

    p = replace(VehicleParams(), friction=math.inf)  # the kinematic regime: no tyre limit
    cr = _commonroad_params(p)
    h = p.dt / p.substeps
    state = VehicleState(p.rear_axle, 0.0, 0.0, 5.0)  # rear axle at the origin
    # Record the wheel angle and speed at every sub-step (one control step per sub-step run).
    sub = replace(p, dt=h, substeps=1)
    ours, deltas, speeds = [], [0.0], [state.speed]
    for k in range(600):  # 6 s of a +-0.6 slalom with throttle
        steer = 0.6 * math.sin(2 * math.pi * k * h / 2.0)
        state = step_vehicle(state, steer, 0.6, 0.0, sub)
        rear = p.rear_axle  # the state is the centre; CommonRoad's KS model, the rear axle
        ours.append((state.x - rear * math.cos(state.yaw), state.y - rear * math.sin(state.yaw)))
        deltas.append(math.radians(p.max_steer_deg) * state.steer)
        speeds.append(state.speed)
    # CommonRoad: x = (x, y, delta, v, psi), inputs = (steering velocity, acceleration), RK4.
    x = np.array([0.0, 0.0, 0.0, 5.0, 0.0])
    theirs = []
    for k in range(600):
        u = [(deltas[k + 1] - deltas[k]) / h, (speeds[k + 1] - speeds[k]) / h]

        def f(s, u=u):
            return np.array(vehicle_dynamics_ks(list(s), u, cr))

        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        theirs.append((x[0], x[1]))
    error = np.hypot(*(np.array(ours) - np.array(theirs)).T)
    assert error.max() < 0.1  # metres over a 38 m slalom (3.6 cm measured): Euler vs RK4
    assert np.ptp(np.array(ours)[:, 1]) > 1.0  # it did weave
