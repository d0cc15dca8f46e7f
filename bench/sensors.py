"""ms per frame of the BEV rasteriser and every sensor, beside bare references measured in the same run.

    python bench/sensors.py [--frames 60] [--scenarios highway intersection-left] [--threads 1]

References: the BEV of an empty scene (no map, no actors: allocation and bookkeeping only) and, when the
simulator runs, its own step. Scenes are recorded first (zero-steer, light throttle), then every
component is timed on the same recorded scenes; figures are medians over frames.
"""
from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np

from schemas import FrameSchemaConfig
from datatools.bev.rasterize import BevHistory, BevRasterizer
from datatools.bev.static_map import static_map_for
from datatools.bev.synthetic_scene import busy_highway_scene, make_scene
from datatools.sensors import CameraRig, EgoSensors, Lidar, LidarConfig, SensorSuite, default_cameras, measurements
from datatools.sim.state import MapGeometry


def per_frame_ms(fn, scenes, repeat: int = 1) -> float:
    times = []
    for sc in scenes:
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn(sc)
        times.append((time.perf_counter() - t0) / repeat * 1e3)
    return statistics.median(times)


def record(scenario: str, frames: int):
    # deferred: only the `sim SCENARIO` rows start highway-env; the rest runs on synthetic scenes
    from datatools.sim.scenarios import make_scenario

    sim = make_scenario(scenario, seed=0)
    scene = sim.reset(0)
    scenes, step_ms = [scene], []
    while len(scenes) < frames and not scene.done:
        t0 = time.perf_counter()
        scene = sim.step([0.1, 0.0])
        step_ms.append((time.perf_counter() - t0) * 1e3)
        scenes.append(scene)
    sim.close()
    return scenes, statistics.median(step_ms) if step_ms else float("nan")


def synthetic(frames: int):
    return [busy_highway_scene(n_actors=20, seed=0, step=i, ego_x=2.0 * i) for i in range(frames)], float("nan")


def bench_scenes(name: str, scenes, sim_ms: float) -> list[tuple[str, float]]:
    rows: list[tuple[str, float]] = []
    empty = make_scene(MapGeometry([], name="empty"), scenes[0].ego.pose)
    bare = BevRasterizer()
    rows.append(("BEV, empty scene (reference)", per_frame_ms(lambda s: bare.rasterize(empty), scenes)))
    if not np.isnan(sim_ms):
        rows.append(("simulator step (reference)", sim_ms))
    sm = static_map_for(scenes[0].map)
    for mode in ("raster", "polygons"):
        if mode == "raster" and not sm.fits_raster(5.0):
            continue
        rast, hist = BevRasterizer(static=mode), BevHistory()
        rast.rasterize(scenes[0], hist)  # the map raster is built once per map, outside the timing
        rows.append((f"BEV static={mode}", per_frame_ms(lambda s: rast.rasterize(s, hist), scenes)))
    for distortion in (False, True):
        rig = CameraRig(default_cameras(distortion=distortion), noise_std=2.0)
        for cam in rig.cameras:
            label = f"camera {cam.name} {cam.cfg.width}x{cam.cfg.height}" + (" distorted" if distortion else "")
            rows.append((label, per_frame_ms(lambda s, c=cam: rig.render_one(c, s), scenes)))
    for res in (0.5, 1.0, 1.8):
        lidar = Lidar(LidarConfig(horizontal_res_deg=res))
        n = statistics.median(len(lidar.sweep(s)) for s in scenes[:10])
        rows.append((f"LiDAR 64 rings @ {res} deg ({n:.0f} returns)", per_frame_ms(lidar.read, scenes)))
    ego = EgoSensors()
    rows.append(("IMU + GNSS + speed + measurements",
                 per_frame_ms(lambda s: (ego.read(s), measurements((0, 0, 0), s)), scenes, repeat=20)))
    suite = SensorSuite(FrameSchemaConfig())
    rows.append(("SensorSuite.read, schema defaults (all sensors)", per_frame_ms(lambda s: suite.read(s, (0, 0, 0)), scenes)))
    dist = SensorSuite(FrameSchemaConfig(cameras=default_cameras(distortion=True), camera_depth=True, camera_semantic=True))
    rows.append(("SensorSuite.read, distorted + depth + semantic", per_frame_ms(lambda s: dist.read(s, (0, 0, 0)), scenes)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--scenarios", nargs="*", default=["highway", "intersection-left"])
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (1: the one-core budget)")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    sources = [("synthetic busy highway (20 cars)", lambda: synthetic(args.frames))]
    sources += [(f"sim {s}", lambda s=s: record(s, args.frames)) for s in args.scenarios]
    for title, load in sources:
        try:
            scenes, sim_ms = load()
        except Exception as e:  # a benchmark reports what it could not run and carries on
            print(f"\n== {title}: skipped ({type(e).__name__}: {e})")
            continue
        rows = bench_scenes(title, scenes, sim_ms)
        ref = rows[0][1]
        sim_ref = next((v for k, v in rows if k.startswith("simulator")), float("nan"))
        print(f"\n== {title}: {len(scenes)} frames, OpenCV threads {args.threads}")
        print(f"{'component':52s} {'ms/frame':>9s} {'x empty BEV':>12s} {'x sim step':>11s}")
        for label, ms in rows:
            print(f"{label:52s} {ms:9.3f} {ms / ref:12.1f} {ms / sim_ref if sim_ref == sim_ref else float('nan'):11.2f}")


if __name__ == "__main__":
    main()
