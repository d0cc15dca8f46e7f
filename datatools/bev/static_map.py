"""Static road geometry of one map, prepared once for every per-frame raster (BEV, camera ground, LiDAR).

Two forms of the same geometry:

* chunked world-frame polygons (lane surfaces) and polylines (markings), each with a bounding box, drawn
  per frame with OpenCV after culling to the view. Every lane chunk is filled on its own: one multi-contour
  ``fillPoly`` uses the even-odd rule and punches holes where lanes overlap (junctions, merges).
* a world label raster drawn once from those polygons (bit 0 road, bit 1 broken marking, bit 2 solid
  marking); a view is then one ``warpAffine`` / ``warpPerspective`` with nearest sampling.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from datatools.sim.state import LINE_CONTINUOUS, LINE_CONTINUOUS_LINE, LINE_STRIPED, MapGeometry
from schemas.errors import DrivekitError

ROAD_BIT, BROKEN_BIT, SOLID_BIT = 1, 2, 4
SUBPIXEL_BITS = 3  # OpenCV draws at 1/8 px so sub-pixel geometry survives the integer coordinates
MARKING_THICKNESS_PX = 2
DEFAULT_CHUNK_M = 20.0
# a whole-map raster above this many pixels is not built at full resolution (16 MB; highway-env's largest
# map, the roundabout, needs 3 Mpx at 5 px/m)
MAX_RASTER_PIXELS = 16_000_000


def _chunk_bounds(points: np.ndarray, chunk_m: float) -> list[tuple[int, int]]:
    """Index ranges [i0, i1] (inclusive, consecutive ranges share one point) of about chunk_m of arc length."""
    n = len(points)
    if n < 2:
        return []
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    out, i0 = [], 0
    while i0 < n - 1:
        i1 = int(np.searchsorted(s, s[i0] + chunk_m, side="right")) - 1
        i1 = min(max(i1, i0 + 1), n - 1)
        out.append((i0, i1))
        i0 = i1
    return out


def _bbox(pts: np.ndarray) -> np.ndarray:
    return np.concatenate([pts.min(axis=0), pts.max(axis=0)])


@dataclass
class GeometryChunks:
    """Polygons (lane surface pieces) and polylines (markings) in the world frame, with (xmin, ymin, xmax, ymax)."""

    road: list[np.ndarray]
    road_bbox: np.ndarray  # (P, 4)
    solid: list[np.ndarray]
    solid_bbox: np.ndarray
    broken: list[np.ndarray]
    broken_bbox: np.ndarray

    @property
    def bounds(self) -> tuple[float, float, float, float] | None:
        boxes = [b for b in (self.road_bbox, self.solid_bbox, self.broken_bbox) if len(b)]
        if not boxes:
            return None
        allb = np.concatenate(boxes)
        return (float(allb[:, 0].min()), float(allb[:, 1].min()), float(allb[:, 2].max()), float(allb[:, 3].max()))


def chunk_map(geometry: MapGeometry, chunk_m: float = DEFAULT_CHUNK_M) -> GeometryChunks:
    road, solid, broken = [], [], []
    for lane in geometry.lanes:
        left = np.asarray(lane.left, np.float64)
        right = np.asarray(lane.right, np.float64)
        for i0, i1 in _chunk_bounds(np.asarray(lane.centerline, np.float64), chunk_m):
            road.append(np.concatenate([left[i0:i1 + 1], right[i0:i1 + 1][::-1]]))
        for border, kind in ((left, lane.line_types[0]), (right, lane.line_types[1])):
            target = solid if kind in (LINE_CONTINUOUS, LINE_CONTINUOUS_LINE) else broken if kind == LINE_STRIPED else None
            if target is None:
                continue
            for i0, i1 in _chunk_bounds(border, chunk_m):
                target.append(border[i0:i1 + 1].copy())

    def boxes(polys):
        return np.array([_bbox(p) for p in polys]).reshape(-1, 4)

    return GeometryChunks(road, boxes(road), solid, boxes(solid), broken, boxes(broken))


def to_cv_points(pixels: np.ndarray) -> np.ndarray:
    """Continuous pixel coordinates (pixel (r, c) covers [c, c+1) x [r, r+1)) -> OpenCV fixed-point int32."""
    return np.round((pixels - 0.5) * (1 << SUBPIXEL_BITS)).astype(np.int32)


def apply_affine(affine: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ affine[:, :2].T + affine[:, 2]


class StaticMap:
    """One map's static geometry: culled per-frame drawing and cached world label rasters."""

    def __init__(self, geometry: MapGeometry, chunk_m: float = DEFAULT_CHUNK_M):
        self.name = geometry.name
        self.chunks = chunk_map(geometry, chunk_m)
        self._rasters: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------------ per-frame drawing
    @staticmethod
    def _visible(bbox: np.ndarray, view: tuple[float, float, float, float]) -> np.ndarray:
        if not len(bbox):
            return np.zeros(0, bool)
        x0, y0, x1, y1 = view
        return (bbox[:, 2] >= x0) & (bbox[:, 0] <= x1) & (bbox[:, 3] >= y0) & (bbox[:, 1] <= y1)

    def draw(self, road: np.ndarray | None, lane: np.ndarray | None, world_to_px: np.ndarray,
             view: tuple[float, float, float, float], road_value: int = 255, solid_value: int = 255,
             broken_value: int = 120, thickness: int = MARKING_THICKNESS_PX) -> None:
        """Draw road polygons into `road` and markings into `lane` (solid over broken) through a 2x3 affine.

        `view` is the world-frame box (xmin, ymin, xmax, ymax) that can reach the image; chunks outside it
        are skipped.
        """
        c = self.chunks
        if road is not None:
            for i in np.flatnonzero(self._visible(c.road_bbox, view)):
                cv2.fillPoly(road, [to_cv_points(apply_affine(world_to_px, c.road[i]))], road_value,
                             lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)
        if lane is not None:
            for polys, bbox, value in ((c.broken, c.broken_bbox, broken_value), (c.solid, c.solid_bbox, solid_value)):
                vis = np.flatnonzero(self._visible(bbox, view))
                if len(vis):
                    # open polylines never punch holes, so one call per marking type is safe
                    cv2.polylines(lane, [to_cv_points(apply_affine(world_to_px, polys[i])) for i in vis], False,
                                  value, thickness=thickness, lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)

    # ------------------------------------------------------------------ whole-map raster
    def fits_raster(self, px_per_m: float, margin_m: float = 2.0) -> bool:
        b = self.chunks.bounds
        if b is None:
            return True
        w = (b[2] - b[0] + 2 * margin_m) * px_per_m
        h = (b[3] - b[1] + 2 * margin_m) * px_per_m
        return w * h <= MAX_RASTER_PIXELS

    def raster_ppm(self, wanted_px_per_m: float) -> float:
        """The largest resolution <= wanted whose whole-map raster fits MAX_RASTER_PIXELS."""
        b = self.chunks.bounds
        if b is None or self.fits_raster(wanted_px_per_m):
            return wanted_px_per_m
        area_m2 = (b[2] - b[0] + 4) * (b[3] - b[1] + 4)
        return math.sqrt(MAX_RASTER_PIXELS / area_m2) * 0.99

    def label_raster(self, px_per_m: float, margin_m: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """(raster uint8 of ROAD_BIT | BROKEN_BIT | SOLID_BIT, 2x3 affine world -> continuous raster pixels).

        The raster is north-up: raster column grows with world x, raster row grows with -world y.
        """
        key = float(px_per_m)
        if key in self._rasters:
            return self._rasters[key]
        b = self.chunks.bounds or (0.0, 0.0, 0.0, 0.0)
        x0, y1 = b[0] - margin_m, b[3] + margin_m
        w = max(1, int(math.ceil((b[2] - b[0] + 2 * margin_m) * px_per_m)))
        h = max(1, int(math.ceil((b[3] - b[1] + 2 * margin_m) * px_per_m)))
        if w * h > MAX_RASTER_PIXELS * 1.01:
            raise DrivekitError(f"map {self.name!r} needs a {w}x{h} raster at {px_per_m} px/m; "
                                f"use StaticMap.raster_ppm() for a resolution that fits")
        affine = np.array([[px_per_m, 0.0, -px_per_m * x0], [0.0, -px_per_m, px_per_m * y1]])
        everything = (-math.inf, -math.inf, math.inf, math.inf)
        road = np.zeros((h, w), np.uint8)
        broken = np.zeros((h, w), np.uint8)
        solid = np.zeros((h, w), np.uint8)
        thick = max(1, int(round(MARKING_THICKNESS_PX * px_per_m / 5.0)))
        self.draw(road, None, affine, everything, road_value=ROAD_BIT)
        self.draw(None, broken, affine, everything, solid_value=0, broken_value=BROKEN_BIT, thickness=thick)
        self.draw(None, solid, affine, everything, solid_value=SOLID_BIT, broken_value=0, thickness=thick)
        raster = road | broken | solid
        self._rasters[key] = (raster, affine)
        return raster, affine


class _StaticMapCache:
    """StaticMap per MapGeometry object (identity), so BEV, cameras and LiDAR share one preparation."""

    def __init__(self, size: int = 8):
        self.size = size
        self._items: list[tuple[weakref.ref, StaticMap]] = []

    def get(self, geometry: MapGeometry) -> StaticMap:
        for ref, sm in self._items:
            if ref() is geometry:
                return sm
        sm = StaticMap(geometry)
        self._items = [(r, s) for r, s in self._items if r() is not None][-(self.size - 1):]
        self._items.append((weakref.ref(geometry), sm))
        return sm


_CACHE = _StaticMapCache()


def static_map_for(geometry: MapGeometry) -> StaticMap:
    """The shared StaticMap of `geometry` (built on first use, kept while the geometry object lives)."""
    return _CACHE.get(geometry)
