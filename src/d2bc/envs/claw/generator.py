"""Procedural Claw scenes: one to three of five toy shapes on one fixed background.

Scenes are drawn on a 64 x 64 grid (the mask resolution) with 4x supersampled edges, then
averaged down to the 32 x 32 RGB observation. An action a = (x, y) is a point in [0, 1]^2 of
the image (x to the right, y down); the valid-action mask marks the 64 x 64 pixels covered by
an object. Distances are reported in mask pixels (1/64 of the image width).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path as PolygonPath
from scipy.ndimage import maximum_filter

MASK_SIZE = 64
OBS_SIZE = 32
SUPERSAMPLE = 4
SHAPES = ("ball", "block", "triangle", "star", "cross")
COLOURS = {  # distinct toy colours, RGB in [0, 1]
    "ball": (0.90, 0.20, 0.15),
    "block": (0.15, 0.45, 0.90),
    "triangle": (0.95, 0.80, 0.10),
    "star": (0.60, 0.25, 0.80),
    "cross": (0.15, 0.75, 0.35),
}


@dataclass
class ClawScene:
    """One observation with everything needed to score actions on it."""

    image: np.ndarray  # (32, 32, 3) uint8 observation
    mask: np.ndarray  # (64, 64) bool, union of objects
    labels: np.ndarray  # (64, 64) int8, object index per pixel, -1 for background
    shapes: tuple[str, ...]

    @property
    def num_objects(self) -> int:
        return len(self.shapes)


def _outline(shape: str) -> np.ndarray:
    """Polygon of a shape of unit 'radius' centred at the origin."""
    if shape == "ball":
        t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        return np.stack([np.cos(t), np.sin(t)], 1)
    if shape == "block":
        return np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * 0.8
    if shape == "triangle":
        t = np.pi / 2 + np.arange(3) * 2 * np.pi / 3
        return np.stack([np.cos(t), np.sin(t)], 1) * 1.1
    if shape == "star":
        t = np.pi / 2 + np.arange(10) * np.pi / 5
        r = np.where(np.arange(10) % 2 == 0, 1.15, 0.5)
        return np.stack([r * np.cos(t), r * np.sin(t)], 1)
    arm = 0.35  # cross: a plus sign
    return np.array(
        [[-arm, -1], [arm, -1], [arm, -arm], [1, -arm], [1, arm], [arm, arm], [arm, 1],
         [-arm, 1], [-arm, arm], [-1, arm], [-1, -arm], [-arm, -arm]]
    )  # fmt: skip


def fixed_background() -> np.ndarray:
    """The one background of every scene: a smooth, lightly textured table top (64x64x3)."""
    rng = np.random.default_rng(20240613)
    coarse = rng.uniform(-1, 1, (5, 5))
    grid = np.linspace(0, 4, MASK_SIZE)
    i0 = np.clip(grid.astype(int), 0, 3)
    f = grid - i0
    rows = coarse[i0] * (1 - f)[:, None] + coarse[i0 + 1] * f[:, None]
    smooth = rows[:, i0] * (1 - f)[None, :] + rows[:, i0 + 1] * f[None, :]
    base = np.array([0.62, 0.52, 0.40])
    shade = 0.06 * smooth[..., None] + 0.03 * np.linspace(-1, 1, MASK_SIZE)[:, None, None]
    return np.clip(base + shade, 0, 1)


class ClawGenerator:
    """Seeded scene generator. Object count, pose and scale are drawn per scene."""

    def __init__(
        self,
        seed: int,
        min_objects: int = 1,
        max_objects: int = 3,
        scale_range: tuple[float, float] = (5.0, 9.0),  # radius in mask pixels
    ) -> None:
        if not 1 <= min_objects <= max_objects <= len(SHAPES):
            raise ValueError(
                f"objects per scene must satisfy 1 <= min <= max <= {len(SHAPES)}, "
                f"got {min_objects}..{max_objects}"
            )
        self.rng = np.random.default_rng(seed)
        self.min_objects, self.max_objects = min_objects, max_objects
        self.scale_range = scale_range
        self.background = fixed_background()

    def scene(self, num_objects: int | None = None) -> ClawScene:
        rng = self.rng
        n = num_objects or int(rng.integers(self.min_objects, self.max_objects + 1))
        shapes = tuple(rng.choice(SHAPES, size=n, replace=False))
        side = MASK_SIZE * SUPERSAMPLE
        coverage = np.full((side, side), -1, dtype=np.int8)
        forbidden = np.zeros((side, side), dtype=bool)  # placed objects, grown by 2 mask px
        for k, shape in enumerate(shapes):
            for _ in range(200):  # rejection sampling: objects must not touch
                radius = rng.uniform(*self.scale_range)
                angle = rng.uniform(0, 2 * np.pi)
                margin = radius * 1.2 + 1
                centre = rng.uniform(margin, MASK_SIZE - margin, 2)
                rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
                polygon = _outline(shape) @ rot.T * radius + centre
                inside = self._rasterise(polygon)
                if inside.any() and not (inside & forbidden).any():
                    coverage[inside] = k
                    forbidden |= _dilate(inside, SUPERSAMPLE * 2)
                    break
            else:
                raise RuntimeError(f"could not place {n} non-touching objects; lower the scale")
        return self._render(coverage, shapes)

    @staticmethod
    def _rasterise(polygon: np.ndarray) -> np.ndarray:
        """Supersampled coverage of a polygon (mask-pixel coordinates), tested in its bbox only."""
        side = MASK_SIZE * SUPERSAMPLE
        out = np.zeros((side, side), dtype=bool)
        lo = np.clip(np.floor(polygon.min(0) * SUPERSAMPLE).astype(int), 0, side)
        hi = np.clip(np.ceil(polygon.max(0) * SUPERSAMPLE).astype(int) + 1, 0, side)
        xs = (np.arange(lo[0], hi[0]) + 0.5) / SUPERSAMPLE
        ys = (np.arange(lo[1], hi[1]) + 0.5) / SUPERSAMPLE
        xx, yy = np.meshgrid(xs, ys)
        hit = PolygonPath(polygon).contains_points(np.stack([xx.ravel(), yy.ravel()], 1))
        out[lo[1] : hi[1], lo[0] : hi[0]] = hit.reshape(xx.shape)
        return out

    def _render(self, coverage: np.ndarray, shapes: tuple[str, ...]) -> ClawScene:
        s = SUPERSAMPLE
        colour64 = self.background.copy()
        for k, shape in enumerate(shapes):
            share = (coverage == k).reshape(MASK_SIZE, s, MASK_SIZE, s).mean(axis=(1, 3))
            colour64 += share[..., None] * (np.asarray(COLOURS[shape]) - colour64)
        obs = colour64.reshape(OBS_SIZE, 2, OBS_SIZE, 2, 3).mean(axis=(1, 3))
        # A mask pixel is valid when its centre lies on an object (centre sample of the 4x4).
        centre = coverage[s // 2 :: s, s // 2 :: s]
        return ClawScene(
            image=np.clip(np.rint(obs * 255), 0, 255).astype(np.uint8),
            mask=centre >= 0,
            labels=centre.astype(np.int8),
            shapes=shapes,
        )

    def valid_action(self, scene: ClawScene) -> np.ndarray:
        """One uniformly drawn valid point (x, y) in [0, 1]^2: a mask pixel plus sub-pixel jitter."""
        rows, cols = np.nonzero(scene.mask)
        j = int(self.rng.integers(len(rows)))
        jitter = self.rng.uniform(0, 1, 2)
        return np.array([(cols[j] + jitter[0]) / MASK_SIZE, (rows[j] + jitter[1]) / MASK_SIZE])


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Square dilation by `radius` cells (keeps objects apart)."""
    return maximum_filter(mask.view(np.uint8), size=2 * radius + 1).astype(bool)
