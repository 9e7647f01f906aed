"""What a policy sees: how environment frames become its input. Saved in the policy's
config.json by the trainer and read back typed, so a rollout builds exactly the training input.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from d2bc.data.frames import FrameStack
from d2bc.errors import D2BCError


@dataclass(frozen=True)
class ObservationSpec:
    frame_stack: int  # frames per input, oldest first
    grayscale: bool  # luma (ITU-R 601) per frame, else the RGB channels
    # The first k - 1 steps of an episode: the current frame repeated (the paper's CARLA input)
    # or the episode's first frame (gymnasium's FrameStackObservation, CarRacing).
    stack_start: str
    env_id: str | None  # the training store's environment
    shape_chw: tuple[int, int, int]  # the input tensor: channels, height, width; uint8 frames

    @property
    def size(self) -> int:
        return int(self.shape_chw[-1])

    def frame_stack_for_rollout(self) -> FrameStack:
        """A fresh online stack that builds this policy's input from raw frames, exactly as
        its training data was built (one per environment)."""
        return FrameStack(self.frame_stack, self.grayscale, self.stack_start)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "shape_chw": list(self.shape_chw)}

    @classmethod
    def from_saved(cls, observation: dict[str, Any] | None, source: str) -> ObservationSpec:
        """Read a saved policy's "observation" section. Policies saved before `stack_start`
        was recorded were trained with the episode's first frame repeated."""
        observation = observation or {}
        missing = [k for k in ("frame_stack", "grayscale", "shape_chw") if k not in observation]
        if missing:
            raise D2BCError(
                f"{source}: the observation section lacks {missing}; this policy cannot say "
                "how to build its input (was it saved by `d2bc train`?)"
            )
        return cls(
            frame_stack=int(observation["frame_stack"]),
            grayscale=bool(observation["grayscale"]),
            stack_start=str(observation.get("stack_start", "first")),
            env_id=observation.get("env_id"),
            shape_chw=tuple(int(v) for v in observation["shape_chw"]),
        )
