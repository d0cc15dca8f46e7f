"""Synthetic frames that follow a FrameSchema: realistic value ranges, for tests and benchmarks."""
from __future__ import annotations

import zlib

import cv2
import numpy as np

from .bev import BevLayout
from .frame import FrameSchema


def _stable_seed(*parts) -> int:
    # hash() of a str changes from process to process; a dataset written twice must hold the same bytes
    return zlib.crc32(repr(parts).encode())


def synthetic_bev(layout: BevLayout, episode_id: str, step: int, seed: int = 0) -> np.ndarray:
    """A BEV raster with the structure of a real one: a curving multi-lane road, solid and broken lane
    markings, a 16 px route along the ego lane, and rotated vehicle boxes that move between history steps.

    The scene is fixed per episode and the ego drives through it, so consecutive frames differ the way
    real ones do (a plain frame of axis-aligned bars compresses ~1000x, far better than real masks).
    """
    scene = np.random.default_rng(_stable_seed("bev", episode_id, seed))
    size, ppm = layout.size_px, layout.px_per_m
    ego_row, ego_col = size - layout.ego_from_bottom_px, size // 2
    n_lanes = int(scene.integers(2, 5))
    lane_w = 3.75 * ppm
    ego_lane = int(scene.integers(0, n_lanes))
    amp, wavelength, phase = scene.uniform(2, 12), scene.uniform(60, 160), scene.uniform(0, 2 * np.pi)
    travelled_m = step * 1.5  # ~15 m/s at 10 Hz
    rows = np.arange(-20, size + 21, 4, dtype=np.float64)
    ahead_m = (ego_row - rows) / ppm + travelled_m

    def centre_col(ahead):  # road centre line in pixels for a distance ahead of the episode start
        return ego_col + (amp * np.sin(2 * np.pi * ahead / wavelength + phase)
                          - amp * np.sin(2 * np.pi * travelled_m / wavelength + phase)) * ppm

    left_edge = centre_col(ahead_m) - (ego_lane + 0.5) * lane_w

    def line(offset_px):
        return np.stack([left_edge + offset_px, rows], -1).round().astype(np.int32)

    m = np.zeros(layout.shape, np.uint8)
    road = np.concatenate([line(0), line(n_lanes * lane_w)[::-1]])
    cv2.fillPoly(m[0], [road], 255)
    lane_ch = m[2]
    for k in (0, n_lanes):
        cv2.polylines(lane_ch, [line(k * lane_w)], False, 255, 1)
    dash_px = 3 * ppm
    for k in range(1, n_lanes):
        pts = line(k * lane_w)
        on = ((ahead_m * ppm) // dash_px) % 4 == 0  # 3 m painted, 9 m gap
        for a, b, draw in zip(pts[:-1], pts[1:], on[:-1]):
            if draw:
                cv2.line(lane_ch, tuple(int(v) for v in a), tuple(int(v) for v in b), 120, 1)
    route = line((ego_lane + 0.5) * lane_w)
    cv2.polylines(m[layout.route_channel], [route[rows <= ego_row + 2]], False, 255, 16)

    n_vehicles = int(scene.integers(3, 9))
    lanes = scene.integers(0, n_lanes, n_vehicles)
    starts = scene.uniform(-10, 60, n_vehicles)
    speeds = scene.uniform(8, 20, n_vehicles)
    vehicle_channels = [i for i, c in enumerate(layout.channels) if c.name.startswith("vehicle.")]
    for ch, hist in zip(vehicle_channels, layout.history_steps):
        t = (step + hist + 1) * 0.1
        for lane, s0, v in zip(lanes, starts, speeds):
            ahead = s0 + v * t
            row = ego_row - (ahead - travelled_m) * ppm
            if not -30 < row < size + 30:
                continue
            d = 1.0 / ppm
            col = (centre_col(np.array([ahead]))[0] - (ego_lane + 0.5) * lane_w + (lane + 0.5) * lane_w)
            slope = (centre_col(np.array([ahead + d]))[0] - centre_col(np.array([ahead]))[0]) / (d * ppm)
            angle = np.degrees(np.arctan(slope))
            box = cv2.boxPoints(((col, row), (2.0 * ppm, 4.6 * ppm), -angle)).round().astype(np.int32)
            cv2.fillPoly(m[ch], [box], 255)
    return m


def synthetic_frame(schema: FrameSchema, episode_id: str, step: int, seed: int = 0,
                    rng: np.random.Generator | None = None) -> dict:
    rng = rng or np.random.default_rng(_stable_seed(episode_id, step, seed))
    frame: dict = {}
    for spec in schema:
        if spec.optional and spec.name not in schema.fields:
            continue
        n = spec.name
        if n == "episode_id":
            frame[n] = episode_id
        elif n == "step":
            frame[n] = np.int64(step)
        elif n == "t_ns":
            frame[n] = np.int64(step * 100_000_000)
        elif n == "seed":
            frame[n] = np.int64(seed)
        elif n.endswith(".image"):
            h, w, _ = spec.shape
            yy, xx = np.mgrid[0:h, 0:w]
            base = np.stack([(xx * 255 // max(w - 1, 1)), (yy * 255 // max(h - 1, 1)),
                             np.full_like(xx, (step * 7) % 255)], -1).astype(np.int16)
            base[h // 2 - 5:h // 2 + 5, (step * 3) % w:(step * 3) % w + 12] = 30  # a dark "car"
            frame[n] = np.clip(base + rng.integers(-3, 4, base.shape), 0, 255).astype(np.uint8)
        elif n.endswith(".intrinsics"):
            cam = n.split(".")[1]
            cfg = next(c for c in schema.config.cameras if c.name == cam)
            frame[n] = cfg.intrinsics()
        elif n.endswith(".extrinsics"):
            frame[n] = np.eye(4, dtype=np.float32)
        elif n.endswith(".distortion"):
            frame[n] = np.zeros(5, np.float32)
        elif n.endswith(".depth"):
            frame[n] = rng.uniform(1, 100, spec.shape).astype(np.float16)
        elif n.endswith(".semantic"):
            frame[n] = rng.integers(0, 5, spec.shape).astype(np.uint8)
        elif n == "lidar.points":
            cnt = int(spec.shape[0] * 0.75)
            pts = np.zeros(spec.shape, np.float32)
            pts[:cnt, :3] = rng.normal(0, 15, (cnt, 3))
            pts[:cnt, 3] = rng.uniform(0, 1, cnt)
            pts[:cnt, 4] = rng.integers(0, 64, cnt)
            frame[n] = pts
            frame["lidar.num_points"] = np.int32(cnt)
        elif n == "lidar.num_points":
            continue
        elif n == "bev.masks":
            frame[n] = synthetic_bev(schema.layout, episode_id, step, seed)
        elif n.startswith("teacher.") and len(spec.shape) >= 1 and n not in ("teacher.alpha", "teacher.beta"):
            x = rng.normal(0, 1, spec.shape).astype(np.float32)
            frame[n] = np.maximum(x, 0)  # post-ReLU taps are half zeros
        elif n in ("teacher.alpha", "teacher.beta"):
            frame[n] = rng.uniform(1.2, 6, 2).astype(np.float32)
        elif spec.dtype == "bool":
            frame[n] = np.bool_(rng.random() < 0.1)
        elif spec.dtype.startswith("int"):
            frame[n] = np.asarray(rng.integers(0, 3, spec.shape), dtype=spec.dtype)
        else:
            frame[n] = rng.normal(0, 1, spec.shape).astype(spec.dtype)
    if "rule_id" in frame:
        frame["rule_id"] = np.int8(1 if frame["rule_override"] else 0)
    return frame


def synthetic_episode(schema: FrameSchema, episode_id: str, n_frames: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [synthetic_frame(schema, episode_id, i, seed=seed, rng=rng) for i in range(n_frames)]
