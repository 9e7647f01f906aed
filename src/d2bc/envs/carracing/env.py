"""gymnasium's CarRacing (v3) as the paper's policies see it (Supplementary Note S1).

The policy input is 4 stacked 96x96 grayscale frames (uint8; the policy scales to [0, 1]),
built by gymnasium's own `FrameStackObservation` over the same luma conversion the training
dataset applies to the stored RGB frames, so a rollout sees exactly what training saw.
Action: (steer in [-1, 1], gas in [0, 1], brake in [0, 1]).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from d2bc.data.frames import to_grayscale

ENV_ID = "CarRacing-v3"
FRAME_STACK = 4
ACTION_NAMES = ("steer", "gas", "brake")
ACTION_LOW = (-1.0, 0.0, 0.0)
ACTION_HIGH = (1.0, 1.0, 1.0)
MAX_STEPS = 1000  # gymnasium's time limit for CarRacing-v3
SUCCESS_SCORE = 900.0


def make_carracing(render_mode: str | None = None) -> gym.Env:
    """The raw environment: RGB (96, 96, 3) observations, continuous actions, 1,000 steps."""
    return gym.make(ENV_ID, continuous=True, render_mode=render_mode)


def stacked(env: gym.Env, frame_stack: int = FRAME_STACK) -> gym.Env:
    """(frame_stack, 96, 96) uint8 grayscale stacks, oldest first, the first frame repeated at
    reset (gymnasium's "reset" padding, as the dataset does at episode starts)."""
    h, w = env.observation_space.shape[:2]
    gray = gym.wrappers.TransformObservation(
        env, to_grayscale, gym.spaces.Box(0, 255, (h, w), np.uint8)
    )
    return gym.wrappers.FrameStackObservation(gray, frame_stack, padding_type="reset")


def make_policy_env(frame_stack: int = FRAME_STACK, render_mode: str | None = None) -> gym.Env:
    return stacked(make_carracing(render_mode), frame_stack)
