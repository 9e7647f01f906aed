"""Recovery demonstrations: perturb what the expert *executes*, record what it *would do*.

Noise injection (DART, Laskey et al. 2017; CIL, Codevilla et al. 2018): during a perturbed
episode an offset is added to the expert's steering (and optionally throttle) before the car
executes it, while the stored label stays the clean expert action at the state the car is in.
The demonstrations then hold states off the expert's line together with the action that
brings the car back, which a clean expert never visits (the compounding-error diagnosis of
docs/results/carla-route.md).

Two named settings (`NOISERS`):

- `d2bc` (this project's, from that diagnosis): square steering pulses of 0.15-0.3 (random
  sign), held 0.3-0.8 s, a pulse starting every 2-4 s; throttle untouched.
- `cil` (the authors' `data_collect.py` constructs CIL's `ExpertNoiser`s, from Roach's
  `carla_gym/utils/expert_noiser.py`: 'Spike' on steering with frequency 25, intensity 4,
  min_noise_time_amount 0.5 s, and 'Throttle' with frequency 15, intensity 10, 2.0 s): once
  per second while idle a pulse starts with probability frequency / 61 and a random sign;
  its offset ramps up at 0.03 x intensity per second (capped at 0.55) for
  min_noise_time_amount + U{0.5 .. 2.0} s, then ramps down from 0.02 x intensity x duration
  at the same rate for as long again, as CIL's `get_noise_removing` does (it can pass zero
  and end slightly on the other side: kept). Steering offsets are scaled by
  25 / (2.3 speed + 5), as CIL does. The intensity is drawn once per noiser, intensity +
  U{-2 .. 2}. CIL turns a negative throttle offset into brake; the paper's action has no
  brake, so here it lowers the throttle (clipped at 0): a documented deviation.

Both run on simulation time (steps of `dt`) with a seeded generator, never the wall clock,
so the same seed gives the same store.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d2bc.errors import D2BCError

NOISERS = ("d2bc", "cil")
# Steps kept before an infraction of a perturbed episode (`collect_driving`): the states of
# the last 2 s are ones even the expert did not recover from under the noise, whose labels
# lead to the infraction the evaluation ends on. This project's choice.
INFRACTION_MARGIN_STEPS = 20


@dataclass(frozen=True)
class SquarePulses:
    """The `d2bc` setting: square pulses on one action dimension."""

    dimension: int = 0  # 0: steer, 1: throttle
    offset: tuple[float, float] = (0.15, 0.3)
    hold_s: tuple[float, float] = (0.3, 0.8)
    every_s: tuple[float, float] = (2.0, 4.0)


@dataclass(frozen=True)
class RampPulses:
    """The `cil` setting's pulse on one action dimension (CIL's ExpertNoiser)."""

    dimension: int
    frequency: int  # pulses started per 61 one-second draws
    intensity: float
    min_time_s: float
    speed_scaled: bool  # steering: offset x 25 / (2.3 speed + 5)


class _Square:
    def __init__(self, spec: SquarePulses, rng: np.random.Generator, dt: float) -> None:
        self.spec, self.rng, self.dt = spec, rng, dt
        self.t = 0.0
        self.next_start = float(rng.uniform(*spec.every_s))
        self.end = -1.0
        self.value = 0.0

    def __call__(self, speed: float) -> float:
        s, t = self.spec, self.t
        if t >= self.next_start:
            sign = 1.0 if self.rng.random() < 0.5 else -1.0
            self.value = sign * float(self.rng.uniform(*s.offset))
            self.end = t + float(self.rng.uniform(*s.hold_s))
            self.next_start = t + float(self.rng.uniform(*s.every_s))
        out = self.value if t < self.end else 0.0
        self.t += self.dt
        return out


class _Ramp:
    """CIL's state machine: idle -> set (ramping up) -> removing (ramping down) -> idle."""

    def __init__(self, spec: RampPulses, rng: np.random.Generator, dt: float) -> None:
        self.spec, self.rng, self.dt = spec, rng, dt
        self.intensity = spec.intensity + int(rng.integers(-2, 3))
        self.t = 0.0
        self.second = 0.0
        self.state = "idle"
        self.start = self.end = 0.0
        self.sign = 1.0
        self.duration = self._duration()

    def _duration(self) -> float:
        return self.spec.min_time_s + int(self.rng.integers(50, 201)) / 100.0

    def _offset(self) -> float:
        rate, t = 0.03 * self.intensity, self.t
        if self.state == "set":
            return self.sign * min(0.55, 0.001 + (t - self.start) * rate)
        peak = min(0.55, 0.001 + (self.end - self.start) * 0.02 * self.intensity)
        return self.sign * (peak - (t - self.end) * rate)

    def __call__(self, speed: float) -> float:
        t = self.t
        tick = t - self.second >= 1.0 - 1e-9
        if tick:
            self.second = t
        if self.state == "set" and t - self.start >= self.duration:
            self.state, self.end = "removing", t
        ended = self.state == "removing" and t - self.end > self.duration
        if ended:  # CIL starts no new pulse in the call that ends one
            self.state, self.duration = "idle", self._duration()
        if (self.state == "idle" and tick and not ended
                and int(self.rng.integers(0, 61)) < self.spec.frequency):  # fmt: skip
            self.state, self.start = "set", t
            self.sign = 1.0 if self.rng.random() < 0.5 else -1.0
        out = 0.0 if self.state == "idle" else self._offset()
        if self.spec.speed_scaled:
            out *= 25.0 / (2.3 * speed + 5.0)
        self.t += self.dt
        return out


SETTINGS = {
    "d2bc": (SquarePulses(),),
    "cil": (
        RampPulses(0, frequency=25, intensity=4.0, min_time_s=0.5, speed_scaled=True),
        RampPulses(1, frequency=15, intensity=10.0, min_time_s=2.0, speed_scaled=False),
    ),
}


class ActionNoiser:
    """Perturbs an expert action step by step; `offset(speed)` is this step's (steer, throttle)
    offset, `__call__(action, speed)` the executed action, clipped to the action bounds."""

    LOW = np.array([-1.0, 0.0], np.float32)
    HIGH = np.array([1.0, 1.0], np.float32)

    def __init__(self, name: str, seed: int | list[int], dt: float = 0.1) -> None:
        if name not in SETTINGS:
            raise D2BCError(f"noise {name!r} is unknown: expected one of {NOISERS}")
        rng = np.random.default_rng(seed)
        self.name = name
        self.pulses = [
            (_Square if isinstance(s, SquarePulses) else _Ramp)(s, rng, dt) for s in SETTINGS[name]
        ]
        self.dims = [s.dimension for s in SETTINGS[name]]

    def offset(self, speed: float) -> np.ndarray:
        out = np.zeros(2, np.float32)
        for dim, pulse in zip(self.dims, self.pulses, strict=True):
            out[dim] += pulse(speed)
        return out

    def __call__(self, action: np.ndarray, speed: float) -> np.ndarray:
        executed = np.asarray(action, np.float32) + self.offset(speed)
        return np.clip(executed, self.LOW, self.HIGH).astype(np.float32)
