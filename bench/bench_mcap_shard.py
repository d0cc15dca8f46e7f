"""MCAP shard size and speed on synthetic frames, beside baselines measured in the same run.

    python bench/bench_mcap_shard.py [--episodes 2 --frames 30] [--small]

Baselines: the same arrays written as raw bytes to one file and read back with numpy (no compression, no
encoding: what the disk alone costs), and the Zarr shard format when it is installed.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from datatools.store.base import EpisodeMeta, EpisodeOutcome
from datatools.store.mcap import McapShardWriter, open_mcap_shard
from schemas import CameraConfig, FrameSchema, FrameSchemaConfig
from schemas.synthetic import synthetic_episode


def raw_nbytes(frame: dict) -> int:
    return sum(len(v.encode()) if isinstance(v, str) else np.asarray(v).nbytes for v in frame.values())


def write_raw(path: Path, episodes: list[list[dict]]) -> None:
    with open(path, "wb") as f:
        for ep in episodes:
            for fr in ep:
                for v in fr.values():
                    f.write(v.encode() if isinstance(v, str) else np.ascontiguousarray(v).tobytes())


def read_raw(path: Path, schema: FrameSchema, n: int) -> None:
    buf = path.read_bytes()
    pos = 0
    for _ in range(n):
        for spec in schema:
            if spec.dtype == "str":
                pos += 4  # episode ids are 4 characters here
                continue
            size = int(np.prod(spec.shape)) * spec.np_dtype.itemsize
            np.frombuffer(buf, spec.np_dtype, size // spec.np_dtype.itemsize, pos).reshape(spec.shape).copy()
            pos += size


def write_shard(writer, episodes):
    for k, ep in enumerate(episodes):
        writer.begin_episode(EpisodeMeta(f"e{k:03d}", "synthetic", k))
        for fr in ep:
            writer.write_frame(fr)
        writer.end_episode(EpisodeOutcome("success", 1.0, len(ep)))
    return writer.commit()


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=30, help="frames per episode")
    ap.add_argument("--small", action="store_true", help="2 cameras 64x48, 256 LiDAR points")
    args = ap.parse_args()
    cfg = FrameSchemaConfig()
    if args.small:
        cfg = cfg.with_(cameras=(CameraConfig("front", 64, 48), CameraConfig("back", 64, 48)), lidar_max_points=256)
    schema = FrameSchema(cfg)
    episodes = [synthetic_episode(schema, f"e{k:03d}", args.frames, seed=k) for k in range(args.episodes)]
    n = args.episodes * args.frames
    raw_per_frame = raw_nbytes(episodes[0][0])
    tmp = Path(tempfile.mkdtemp(prefix="bench-mcap-"))
    rows = []  # (name, bytes/frame, write s, read-all s)
    try:
        t_w, _ = timed(lambda: write_raw(tmp / "raw.bin", episodes))
        t_r, _ = timed(lambda: read_raw(tmp / "raw.bin", schema, n))
        rows.append(("raw bytes", (tmp / "raw.bin").stat().st_size / n, t_w, t_r))

        (tmp / "mcap").mkdir()
        t_w, info = timed(lambda: write_shard(McapShardWriter(tmp / "mcap", "b.mcap", schema), episodes))
        reader = open_mcap_shard(tmp / "mcap" / "b.mcap")
        t_r, _ = timed(lambda: reader.read_fields(schema.names))
        t_scalar, _ = timed(lambda: reader.read_field("speed"))
        reopen = open_mcap_shard(tmp / "mcap" / "b.mcap")
        t_scalar_cold, _ = timed(lambda: reopen.read_field("speed"))
        t_cnn0, _ = timed(lambda: reader.read_field("teacher.cnn0"))
        rand = np.random.default_rng(0).integers(0, n, 20)
        t_rand, _ = timed(lambda: [reader.read_frame(int(r)) for r in rand])
        t_verify, problems = timed(reader.verify)
        rows.append(("mcap", info.nbytes / n, t_w, t_r))

        try:
            # deferred: the Zarr row is optional here; a tree without the Zarr format still measures MCAP
            from datatools.store.formats import FORMATS
            zarr_writer = FORMATS["zarr"].writer
        except Exception:  # the Zarr format is optional here
            zarr_writer = None
        if zarr_writer is not None:
            (tmp / "zarr").mkdir()
            t_w, zinfo = timed(lambda: write_shard(zarr_writer(tmp / "zarr", "b.zarr", schema), episodes))
            zreader = FORMATS["zarr"].open(tmp / "zarr" / "b.zarr")
            t_r, _ = timed(lambda: zreader.read_fields(schema.names) if hasattr(zreader, "read_fields")
                           else [zreader.read_field(f) for f in schema.names])
            rows.append(("zarr", zinfo.nbytes / n, t_w, t_r))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"{n} frames ({args.episodes} episodes), schema: {len(cfg.cameras)} cameras "
          f"{cfg.cameras[0].width}x{cfg.cameras[0].height} {cfg.camera_codec}, {cfg.lidar_max_points} LiDAR points, "
          f"taps {','.join(cfg.taps)} ({cfg.feature_codec}); raw {raw_per_frame / 1024:.0f} KiB/frame")
    base = rows[0]
    print(f"{'format':<10} {'KiB/frame':>10} {'size x raw':>10} {'write fr/s':>11} {'x raw':>7} {'read fr/s':>10} {'x raw':>7}")
    for name, bpf, tw, tr in rows:
        print(f"{name:<10} {bpf / 1024:>10.1f} {bpf / base[1]:>10.3f} {n / tw:>11.1f} {base[2] / tw:>7.3f} "
              f"{n / tr:>10.1f} {base[3] / tr:>7.3f}")
    print(f"mcap: read one scalar field of {n} rows {t_scalar * 1e3:.1f} ms warm, {t_scalar_cold * 1e3:.1f} ms cold; "
          f"teacher.cnn0 {n / t_cnn0:.0f} rows/s; random read_frame {t_rand / len(rand) * 1e3:.1f} ms; "
          f"verify {t_verify:.2f} s ({len(problems)} problems)")


if __name__ == "__main__":
    main()
