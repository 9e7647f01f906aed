"""Bird's-eye view: a pre-rendered town raster and ego-centred, heading-up crops (SPEC 4).

The raster holds one label per pixel (background, road, lane boundary) at `ppm` pixels per
metre; a crop is one affine warp of it (nearest neighbour, so colours stay exact), then a
colour lookup; the route, when shown, is drawn per step on top. Colours are the paper's: blue
road, magenta lane boundaries, black background, yellow planned route (`palette="paper"`);
`palette="authors"` gives the grey levels of the authors' public code (see PALETTES).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from d2bc.envs.driving.town import Town
from d2bc.errors import D2BCError

BACKGROUND, ROAD, BOUNDARY, BROKEN = 0, 1, 2, 3  # BROKEN: a broken lane marking (centre line)
# RGB per label, then the route's colour, per palette. Policies see the luma (ITU-R 601) of
# these frames (`d2bc.data.frames`):
# - paper (default; Sec. 5.3): blue road, magenta lane boundaries (broken markings too),
#   yellow route, black background -> grey levels road 29, boundary 105, route 226;
# - authors (their public CARLA code, an earlier version than the paper's, takes its masks
#   through a luma dot product): road 76, lane line 105, broken marking 89, route 226, drawn
#   as grey triples so the luma is exactly that level (2.6x the paper's road contrast).
PALETTES = {
    "paper": (np.array([[0, 0, 0], [0, 0, 255], [255, 0, 255], [255, 0, 255]], np.uint8),
              (255, 255, 0)),
    "authors": (np.array([[0, 0, 0], [76, 76, 76], [105, 105, 105], [89, 89, 89]], np.uint8),
                (226, 226, 226)),
}  # fmt: skip
COLOURS, ROUTE_COLOUR = PALETTES["paper"]


@dataclass(frozen=True)
class BEVConfig:
    # Size, scale and ego row: the authors' code (SPEC 4: 192 px at 5 px/m, ego 40 px above
    # the bottom edge, 38.4 m x 38.4 m, 30.4 m ahead).
    size: int = 192  # output is size x size pixels
    ppm: float = 5.0  # pixels per metre
    ego_from_bottom: int = 40  # ego position, pixels above the bottom edge
    # Line widths: this project's choice (the paper gives none; Roach draws lane markings
    # 1-2 px wide at 5 px/m and the route as a band about a lane wide, 1.2 m here).
    boundary_width_m: float = 0.3
    route_width_m: float = 1.2
    palette: str = "paper"  # paper | authors (PALETTES)

    def __post_init__(self) -> None:
        if self.palette not in PALETTES:
            raise D2BCError(f"bev.palette = {self.palette!r}: expected one of {sorted(PALETTES)}")

    def scaled(self, size: int) -> BEVConfig:
        """The same field of view (38.4 m at the paper's settings) at another resolution."""
        f = size / self.size
        return replace(self, size=size, ppm=self.ppm * f,
                       ego_from_bottom=round(self.ego_from_bottom * f))  # fmt: skip


class TownRaster:
    """Labels of a whole town at `ppm` pixels per metre, drawn once from its lane samples."""

    def __init__(self, town: Town, ppm: float = 5.0, margin_m: float = 40.0) -> None:
        xmin, ymin, xmax, ymax = town.extent()
        self.ppm = ppm
        self.origin = np.array([xmin - margin_m, ymin - margin_m])
        width = int(np.ceil((xmax - xmin + 2 * margin_m) * ppm))
        height = int(np.ceil((ymax - ymin + 2 * margin_m) * ppm))
        labels = np.zeros((height, width), np.uint8)
        lanes = town.lanes
        normal = np.stack([-np.sin(lanes.yaw), np.cos(lanes.yaw)], 1)  # vehicle's right
        half = (lanes.width / 2)[:, None]
        right, left = lanes.xy + normal * half, lanes.xy - normal * half
        shift = 4  # sub-pixel precision for OpenCV drawing
        scale = ppm * (1 << shift)
        border_px = max(1, round(0.3 * ppm))
        solid, broken = [], []
        for a, b in town.graph.edges:
            quad = np.array([left[a], right[a], right[b], left[b]])
            cv2.fillConvexPoly(labels, self._fixed(quad, scale), ROAD, cv2.LINE_8, shift)
            same_lane = np.all(lanes.road_lane[a] == lanes.road_lane[b])
            if same_lane and not (lanes.junction[a] or lanes.junction[b]):
                (broken if lanes.broken_left[a] else solid).append(
                    self._fixed(np.array([left[a], left[b]]), scale)
                )
                solid.append(self._fixed(np.array([right[a], right[b]]), scale))
        # Broken markings over solid lines where they meet: in the paper's palette the two
        # labels have one colour, so its frames are those of a single boundary label.
        cv2.polylines(labels, solid, False, BOUNDARY, border_px, cv2.LINE_8, shift)
        cv2.polylines(labels, broken, False, BROKEN, border_px, cv2.LINE_8, shift)
        self.labels = labels
        # Metres from each background pixel to the nearest road pixel (0 on the road).
        self.outside_m = (distance_transform_edt(labels == BACKGROUND) / ppm).astype(np.float32)

    def _fixed(self, xy: np.ndarray, scale: float) -> np.ndarray:
        return np.round((xy - self.origin) * scale).astype(np.int32)

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Metres (CARLA frame) -> raster (col, row) floats."""
        return (np.asarray(xy) - self.origin) * self.ppm

    def distance_outside(self, xy: np.ndarray) -> np.ndarray:
        """How far world points (N, 2) lie outside the driving lanes, metres (0 on them)."""
        px = np.floor(self.to_pixels(np.atleast_2d(xy))).astype(int)
        h, w = self.labels.shape
        ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        out = np.full(len(px), np.inf, np.float32)
        out[ok] = self.outside_m[px[ok, 1], px[ok, 0]]
        return out

    def rgb(self, palette: str = "paper") -> np.ndarray:
        return PALETTES[palette][0][self.labels]


class BEVRenderer:
    """Ego-centred, heading-up crops of a town raster."""

    def __init__(self, raster: TownRaster, config: BEVConfig = BEVConfig()) -> None:
        self.raster = raster
        self.config = config
        # Warping the colour raster itself is 5x cheaper than a colour lookup of each crop.
        self.rgb = raster.rgb(config.palette)
        self.route_colour = tuple(int(v) for v in PALETTES[config.palette][1])

    def crop_matrix(self, x: float, y: float, yaw: float) -> np.ndarray:
        """2x3 affine map from output pixel (u, v) to raster pixel, for cv2.WARP_INVERSE_MAP."""
        c = self.config
        ratio = self.raster.ppm / c.ppm  # raster pixels per output pixel
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        right = np.array([-np.sin(yaw), np.cos(yaw)])
        ego = self.raster.to_pixels((x, y))
        # output u -> lateral (right) offset, v -> backward offset from the ego row.
        col_u, col_v = right * ratio, -fwd * ratio
        u0, v0 = c.size / 2, c.size - c.ego_from_bottom
        offset = ego - col_u * u0 - col_v * v0
        return np.array([[col_u[0], col_v[0], offset[0]], [col_u[1], col_v[1], offset[1]]])

    def world_to_crop(self, xy: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
        """World points (N, 2) -> output pixel (u, v)."""
        c = self.config
        d = np.asarray(xy) - (x, y)
        forward = d @ np.array([np.cos(yaw), np.sin(yaw)])
        lateral = d @ np.array([-np.sin(yaw), np.cos(yaw)])
        return np.stack(
            [c.size / 2 + lateral * c.ppm, c.size - c.ego_from_bottom - forward * c.ppm], 1
        )

    def render(
        self, x: float, y: float, yaw: float, route_xy: np.ndarray | None = None
    ) -> np.ndarray:
        """(size, size, 3) uint8 RGB view; `route_xy` (N, 2) draws the planned route in yellow."""
        c = self.config
        image = cv2.warpAffine(
            self.rgb,
            self.crop_matrix(x, y, yaw),
            (c.size, c.size),
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=tuple(int(v) for v in COLOURS[BACKGROUND]),
        )
        if route_xy is not None and len(route_xy) > 1:
            pts = np.round(self.world_to_crop(route_xy, x, y, yaw) * 16).astype(np.int32)
            width = max(1, round(c.route_width_m * c.ppm))
            cv2.polylines(image, [pts], False, self.route_colour, width, cv2.LINE_8, 4)
        return image
