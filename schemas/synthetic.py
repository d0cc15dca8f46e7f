"""Synthetic frames that follow a FrameSchema: realistic value ranges, for tests and benchmarks."""
from __future__ import annotations

import numpy as np

from .frame import FrameSchema


def synthetic_frame(schema: FrameSchema, episode_id: str, step: int, seed: int = 0,
                    rng: np.random.Generator | None = None) -> dict:
    rng = rng or np.random.default_rng(hash((episode_id, step)) & 0xFFFFFFFF)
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
            c, h, w = spec.shape
            m = np.zeros(spec.shape, np.uint8)
            m[0, :, 60:132] = 255
            m[1, 40:, 88:104] = 255
            m[2, :, 60:62] = 255
            m[2, :, 95:97] = 120
            for k in range(3, 7):
                y0 = 20 + 10 * k + step % 7
                m[k, y0:y0 + 22, 70:80] = 255
            frame[n] = m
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
