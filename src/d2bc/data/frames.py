"""Frames as a policy sees them: luma conversion and k-frame stacks, offline and online.

Training (`stack_indices`, gathered by the dataset) and every rollout (`FrameStack`, one per
environment) build the policy input here, so the two cannot drift apart. The stack is
[t-k+1, ..., t], oldest first; the first k - 1 steps of an episode either repeat the current
frame (`"current"`, paper Sec. 5.3: "for the first three indices, the current frame is
repeated four times") or the episode's first frame (`"first"`, gymnasium's
`FrameStackObservation` with reset padding, which tests keep as the oracle).
"""

from __future__ import annotations

import numpy as np

STACK_STARTS = ("current", "first")

# ITU-R BT.601 luma, the weights of OpenCV's RGB2GRAY and PIL's "L" conversion.
LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def to_grayscale(frames: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB -> (...) uint8 luma, rounded to nearest."""
    gray = frames[..., :3].astype(np.float32) @ LUMA
    return np.clip(np.rint(gray), 0, 255).astype(np.uint8)


def stack_indices(episode_ends: np.ndarray, frame_stack: int, start: str = "current") -> np.ndarray:
    """(N, k) global frame indices: row t holds t - k + 1 + j for j < k. While t is among the
    first k - 1 steps of its episode, `start="current"` repeats t, `"first"` clamps to the
    episode's first frame."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    steps = np.arange(int(ends[-1]) if ends.size else 0, dtype=np.int64)
    episode_of_step = np.searchsorted(ends, steps, side="right")
    offsets = np.arange(-frame_stack + 1, 1, dtype=np.int64)
    table = steps[:, None] + offsets[None, :]
    if start == "first":
        return np.maximum(table, starts[episode_of_step][:, None])
    early = steps - starts[episode_of_step] < frame_stack - 1
    table[early] = steps[early, None]
    return table


class FrameStack:
    """The online twin of `stack_indices`: builds the policy input step by step in a rollout.

    Frames are converted exactly as in training (luma if `grayscale`, channels first); the
    first k - 1 steps of an episode follow `start`, as `stack_indices` does.
    """

    def __init__(self, frame_stack: int, grayscale: bool, start: str = "current") -> None:
        self.frame_stack = frame_stack
        self.grayscale = grayscale
        self.start = start
        self.frames: list[np.ndarray] = []
        self.step = 0

    def _convert(self, frame: np.ndarray) -> np.ndarray:
        if frame.ndim == 3 and self.grayscale:
            frame = to_grayscale(frame)
        return frame[None] if frame.ndim == 2 else frame.transpose(2, 0, 1)

    def reset(self, frame: np.ndarray) -> np.ndarray:
        self.frames = [self._convert(frame)] * self.frame_stack
        self.step = 0
        return self.observation()

    def push(self, frame: np.ndarray) -> np.ndarray:
        self.frames = [*self.frames[1:], self._convert(frame)]
        self.step += 1
        return self.observation()

    def observation(self) -> np.ndarray:
        """(frame_stack x channels, H, W) uint8, oldest frame first."""
        if self.start == "current" and self.step < self.frame_stack - 1:
            return np.concatenate([self.frames[-1]] * self.frame_stack, axis=0)
        return np.concatenate(self.frames, axis=0)
