"""Claw scores: distance to the nearest valid point (the paper's) and mode coverage (ours).

The paper's "Euclidean distance to the nearest valid mask point" admits two readings, both
reported: to the nearest valid pixel *centre* (`mean_distance`, so a miss costs at least half
a pixel) and to the valid *region*, the union of the valid pixels' squares (`exact_distance`,
no half-pixel floor). Both are exactly 0 inside a valid pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from d2bc.envs.claw.generator import MASK_SIZE, ClawScene


def _to_pixels(actions: np.ndarray) -> np.ndarray:
    return np.asarray(actions, dtype=np.float64) * MASK_SIZE


def nearest_valid_distance(actions: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per action (x, y in [0, 1]), the Euclidean distance in mask pixels to the nearest valid
    pixel centre; exactly 0 when the action falls inside a valid pixel.
    """
    points = _to_pixels(actions)
    rows, cols = np.nonzero(mask)
    centres = np.stack([cols + 0.5, rows + 0.5], 1)
    dist, _ = cKDTree(centres).query(points)
    px = np.clip(np.floor(points).astype(int), 0, MASK_SIZE - 1)
    inside = mask[px[:, 1], px[:, 0]]
    return np.where(inside, 0.0, dist)


def exact_valid_distance(actions: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per action, the Euclidean distance in mask pixels to the valid region (0 inside it)."""
    points = _to_pixels(actions)
    rows, cols = np.nonzero(mask)
    centres = np.stack([cols + 0.5, rows + 0.5], 1)
    tree = cKDTree(centres)
    nearest, _ = tree.query(points)
    out = np.empty(len(points))
    for i, (point, d) in enumerate(zip(points, nearest, strict=True)):
        # The nearest square's centre lies within d + sqrt(2)/2 of the point.
        near = centres[tree.query_ball_point(point, d + 0.7072)]
        gap = np.maximum(np.abs(near - point) - 0.5, 0.0)
        out[i] = np.hypot(gap[:, 0], gap[:, 1]).min()
    return out


def object_of_actions(actions: np.ndarray, labels: np.ndarray, tolerance: float) -> np.ndarray:
    """Index of the object each action lands on (within `tolerance` mask pixels), else -1."""
    points = _to_pixels(actions)
    rows, cols = np.nonzero(labels >= 0)
    centres = np.stack([cols + 0.5, rows + 0.5], 1)
    dist, nearest = cKDTree(centres).query(points)
    px = np.clip(np.floor(points).astype(int), 0, MASK_SIZE - 1)
    on_pixel = labels[px[:, 1], px[:, 0]]
    owner = labels[rows[nearest], cols[nearest]]
    return np.where(on_pixel >= 0, on_pixel, np.where(dist <= tolerance, owner, -1))


def mode_coverage(
    actions: np.ndarray, scene: ClawScene, min_share: float = 0.05, tolerance: float = 1.0
) -> float:
    """Fraction of the scene's objects that receive at least `min_share` of the actions."""
    owners = object_of_actions(actions, scene.labels, tolerance)
    shares = np.array([(owners == k).mean() for k in range(scene.num_objects)])
    return float((shares >= min_share).mean())


@dataclass
class ClawScores:
    mean_distance: float  # mask pixels, to the nearest valid pixel centre
    mode_coverage: float
    inside_rate: float
    exact_distance: float = 0.0  # mask pixels, to the valid region

    @classmethod
    def of(cls, actions: np.ndarray, scene: ClawScene) -> ClawScores:
        dist = nearest_valid_distance(actions, scene.mask)
        exact = exact_valid_distance(actions, scene.mask)
        return cls(
            float(dist.mean()),
            mode_coverage(actions, scene),
            float((dist == 0).mean()),
            float(exact.mean()),
        )
