"""The Claw benchmark (paper Sec. 5.2): pick a point on any of the toys in a top-down image."""

from d2bc.envs.claw.generator import ClawGenerator, ClawScene
from d2bc.envs.claw.metrics import ClawScores, mode_coverage, nearest_valid_distance

__all__ = ["ClawGenerator", "ClawScene", "ClawScores", "mode_coverage", "nearest_valid_distance"]
