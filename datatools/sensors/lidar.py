"""Spinning LiDAR ray-cast in numpy against the ground plane and actor boxes.

Rays sit on a fixed (ring x azimuth) grid in the ego frame. The ego neither pitches nor rolls in
highway-env, so every ray's ground hit (range, point, incidence) is precomputed once; per frame only the
actor boxes are intersected, each against the block of rays its azimuth / elevation span can reach
(slab test in the box frame). Ring 0 is the lowest beam. Intensity = material reflectivity x |cos incidence|,
with the ground's material read from the map's label raster (lane paint is bright, asphalt dark).

A sweep is padded to `max_points` rows (x, y, z, intensity, ring); above the budget it is subsampled by
an even stride over the (ring, azimuth) order, so the same scene always gives the same points.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.errors import DrivekitError
from datatools.sim.state import SceneState
from datatools.bev.static_map import BROKEN_BIT, ROAD_BIT, SOLID_BIT, apply_affine, static_map_for
from .cameras import GROUND_PX_PER_M, box_corners_3d

REFLECTIVITY_GRASS, REFLECTIVITY_ROAD, REFLECTIVITY_PAINT, REFLECTIVITY_VEHICLE = 0.35, 0.18, 0.85, 0.6


@dataclass(frozen=True)
class LidarConfig:
    channels: int = 64
    upper_deg: float = 10.0
    lower_deg: float = -20.0
    horizontal_res_deg: float = 1.8  # 200 azimuths: a highway sweep fits 8192 points (bench/sensors.py)
    range_m: float = 70.0
    mount: tuple[float, float, float] = (0.0, 0.0, 2.5)  # ego frame, metres
    range_noise_std_m: float = 0.0
    max_points: int = 8192

    def check(self) -> None:
        if self.channels < 1 or not self.lower_deg < self.upper_deg or self.horizontal_res_deg <= 0:
            raise DrivekitError(f"bad LiDAR config: need channels >= 1, lower_deg < upper_deg and "
                                f"horizontal_res_deg > 0 (got {self.channels}, {self.lower_deg}, {self.upper_deg}, "
                                f"{self.horizontal_res_deg})")
        if self.range_m <= 0 or self.max_points < 1 or self.range_noise_std_m < 0:
            raise DrivekitError(f"bad LiDAR config: range_m, max_points must be > 0 and noise >= 0")


class Lidar:
    def __init__(self, config: LidarConfig | None = None, seed: int = 0):
        self.config = config or LidarConfig()
        self.config.check()
        c = self.config
        self.elevation = np.radians(np.linspace(c.lower_deg, c.upper_deg, c.channels))
        n_az = max(1, int(round(360.0 / c.horizontal_res_deg)))
        self.azimuth = -math.pi + (np.arange(n_az) + 0.5) * (2 * math.pi / n_az)
        self.origin = np.asarray(c.mount, np.float64)
        ce, se = np.cos(self.elevation)[:, None], np.sin(self.elevation)[:, None]
        self.dirs = np.stack([ce * np.cos(self.azimuth)[None], ce * np.sin(self.azimuth)[None],
                              np.broadcast_to(se, (c.channels, n_az))], -1)  # (rings, az, 3)
        dz = self.dirs[..., 2]
        with np.errstate(divide="ignore"):
            t = np.where(dz < -1e-9, -self.origin[2] / np.where(dz < -1e-9, dz, -1.0), np.inf)
        self.ground_t = np.where(t <= c.range_m, t, np.inf)
        self.ground_cos = np.abs(dz)
        self.ring = np.broadcast_to(np.arange(c.channels, dtype=np.float32)[:, None], dz.shape)
        self.rng = np.random.default_rng(seed)
        self._az_step = 2 * math.pi / n_az
        self._el_lo, self._el_step = self.elevation[0], (self.elevation[-1] - self.elevation[0]) / max(c.channels - 1, 1)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ ray blocks
    def _az_columns(self, az_min: float, az_max: float) -> np.ndarray:
        n = len(self.azimuth)
        lo = int(math.floor((az_min + math.pi) / self._az_step - 0.5))
        hi = int(math.ceil((az_max + math.pi) / self._az_step - 0.5))
        return np.arange(lo, hi + 1) % n

    def _rows(self, el_min: float, el_max: float) -> slice:
        if self._el_step == 0:
            return slice(0, len(self.elevation))
        lo = max(0, int(math.floor((el_min - self._el_lo) / self._el_step)))
        hi = min(len(self.elevation) - 1, int(math.ceil((el_max - self._el_lo) / self._el_step)))
        return slice(lo, hi + 1)

    def _hit_boxes(self, scene: SceneState, t_best: np.ndarray, cos_best: np.ndarray, refl: np.ndarray) -> None:
        a = scene.actors
        if not len(a):
            return
        corners = box_corners_3d(a) - self.origin  # (N, 8, 3) relative to the sensor
        dxy = np.linalg.norm(corners[..., :2], axis=-1)
        reach = dxy.min(1) <= self.config.range_m
        n_rows = len(self.elevation)
        for i in np.flatnonzero(reach):
            hl, hw, hh = a.length[i] / 2, a.width[i] / 2, a.height[i] / 2
            centre = np.array([a.x[i], a.y[i], hh]) - self.origin
            c_, s_ = math.cos(a.yaw[i]), math.sin(a.yaw[i])
            rot = np.array([[c_, s_, 0.0], [-s_, c_, 0.0], [0.0, 0.0, 1.0]])  # sensor axes -> box axes
            o = rot @ -centre  # the sensor in box axes
            if abs(o[0]) <= hl and abs(o[1]) <= hw:
                cols = np.arange(len(self.azimuth))  # the sensor stands over the box: every azimuth
            else:
                # seen from outside a convex footprint spans < pi: unwrap around the centre's azimuth
                ref = math.atan2(centre[1], centre[0])
                rel = np.angle(np.exp(1j * (np.arctan2(corners[i, :, 1], corners[i, :, 0]) - ref)))
                cols = self._az_columns(ref + rel.min(), ref + rel.max())
            d_near = max(math.hypot(centre[0], centre[1]) - math.hypot(hl, hw), 1e-3)
            d_far = float(dxy[i].max())
            z_lo, z_hi = centre[2] - hh, centre[2] + hh
            el_hi = math.atan2(z_hi, d_near if z_hi > 0 else d_far)
            el_lo = math.atan2(z_lo, d_near if z_lo < 0 else d_far)
            rows = self._rows(el_lo, el_hi)
            if rows.start >= min(rows.stop, n_rows):
                continue
            d = self.dirs[rows][:, cols] @ rot.T  # (r, c, 3) in box axes
            half = np.array([hl, hw, hh])
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / d
                t1 = (-half - o) * inv
                t2 = (half - o) * inv
            t_near = np.minimum(t1, t2)
            t_enter = t_near.max(-1)
            t_exit = np.maximum(t1, t2).min(-1)
            t_hit = np.where(t_enter > 0, t_enter, t_exit)  # from inside a box: where the ray leaves it
            hit = (t_exit >= np.maximum(t_enter, 0)) & (t_hit > 0)
            if not hit.any():
                continue
            axis = t_near.argmax(-1)
            cos_inc = np.abs(np.take_along_axis(d, axis[..., None], -1)[..., 0])
            block_t = t_best[rows][:, cols]
            better = hit & (t_hit < block_t)
            if not better.any():
                continue
            rr = np.arange(len(self.elevation))[rows]
            ri, ci = np.nonzero(better)
            t_best[rr[ri], cols[ci]] = t_hit[ri, ci]
            cos_best[rr[ri], cols[ci]] = cos_inc[ri, ci]
            refl[rr[ri], cols[ci]] = REFLECTIVITY_VEHICLE

    def _ground_reflectivity(self, scene: SceneState, pts_ego: np.ndarray) -> np.ndarray:
        out = np.full(len(pts_ego), REFLECTIVITY_GRASS, np.float32)
        if scene.map is None or not scene.map.lanes or not len(pts_ego):
            return out
        sm = static_map_for(scene.map)
        raster, affine = sm.label_raster(sm.raster_ppm(GROUND_PX_PER_M))
        c, s = math.cos(scene.ego.yaw), math.sin(scene.ego.yaw)
        wx = scene.ego.x + c * pts_ego[:, 0] - s * pts_ego[:, 1]
        wy = scene.ego.y + s * pts_ego[:, 0] + c * pts_ego[:, 1]
        px = np.floor(apply_affine(affine, np.stack([wx, wy], -1))).astype(np.int64)
        ok = (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] < raster.shape[1]) & (px[:, 1] < raster.shape[0])
        bits = np.zeros(len(pts_ego), np.uint8)
        bits[ok] = raster[px[ok, 1], px[ok, 0]]
        out[(bits & ROAD_BIT) > 0] = REFLECTIVITY_ROAD
        out[(bits & (SOLID_BIT | BROKEN_BIT)) > 0] = REFLECTIVITY_PAINT
        return out

    # ------------------------------------------------------------------ sweep
    def sweep(self, scene: SceneState) -> np.ndarray:
        """All returns of one sweep, (N, 5) float32 x, y, z (ego frame), intensity in [0, 1], ring."""
        t = self.ground_t.copy()
        cos_inc = self.ground_cos.copy()
        refl = np.full(t.shape, -1.0, np.float32)  # -1: ground, material looked up after the hit test
        self._hit_boxes(scene, t, cos_inc, refl)
        valid = np.isfinite(t) & (t <= self.config.range_m)
        tv = t[valid]
        if self.config.range_noise_std_m > 0:
            tv = tv + self.rng.normal(0.0, self.config.range_noise_std_m, tv.shape)
        pts = self.origin + self.dirs[valid] * tv[:, None]
        rv = refl[valid]
        ground = rv < 0
        rv[ground] = self._ground_reflectivity(scene, pts[ground])
        intensity = np.clip(rv * cos_inc[valid], 0.0, 1.0)
        return np.column_stack([pts, intensity, self.ring[valid]]).astype(np.float32)

    def read(self, scene: SceneState) -> tuple[np.ndarray, np.int32]:
        """(max_points, 5) zero-padded sweep and the number of valid rows."""
        pts = self.sweep(scene)
        n = len(pts)
        m = self.config.max_points
        if n > m:
            pts = pts[(np.arange(m) * n) // m]
            n = m
        out = np.zeros((m, 5), np.float32)
        out[:n] = pts
        return out, np.int32(n)


def ego_motion(previous_pose, current_pose) -> np.ndarray:
    """4x4 transform taking points of the previous ego frame into the current one (world poses x, y, yaw)."""
    px, py, pyaw = (float(v) for v in previous_pose)
    cx, cy, cyaw = (float(v) for v in current_pose)

    def world_from(x, y, yaw):
        t = np.eye(4)
        t[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        t[:2, 3] = (x, y)
        return t

    return np.linalg.inv(world_from(cx, cy, cyaw)) @ world_from(px, py, pyaw)


def stack_sweeps(current: np.ndarray, previous: np.ndarray, previous_to_current_transform: np.ndarray,
                 dt_s: float = 0.1) -> np.ndarray:
    """Two sweeps in the current ego frame with a time column: (N1 + N2, C + 1), time 0 now and -dt_s before.

    `current` / `previous` are (N, C >= 3) valid rows (x, y, z, ...); the transform is 4x4 (see ego_motion).
    """
    cur, prev = np.asarray(current, np.float32), np.asarray(previous, np.float32)
    tf = np.asarray(previous_to_current_transform, np.float64)
    if cur.ndim != 2 or prev.ndim != 2 or cur.shape[1] < 3 or cur.shape[1] != prev.shape[1]:
        raise DrivekitError(f"stack_sweeps needs two (N, C>=3) arrays with the same C, got {cur.shape} and {prev.shape}")
    if tf.shape != (4, 4):
        raise DrivekitError(f"previous_to_current_transform must be 4x4, got {tf.shape}")
    moved = prev.copy()
    moved[:, :3] = (prev[:, :3].astype(np.float64) @ tf[:3, :3].T + tf[:3, 3]).astype(np.float32)
    times = np.concatenate([np.zeros(len(cur), np.float32), np.full(len(prev), -dt_s, np.float32)])
    return np.column_stack([np.concatenate([cur, moved]), times])
