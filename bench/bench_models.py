"""CPU figures of the distillation models, each beside a baseline measured in the same run.

    python bench/bench_models.py [--threads N] [--repeat R]

- teacher forward ms/frame at batch 1 (baseline) and batch 64 (with all taps, as the featurizer runs it);
- camera lift alone, forward and forward+backward: IPM (baseline) vs lift-splat, on the same 4 real images;
- student forward ms/sample: camera lift IPM (baseline) vs lift-splat, on the same LiDAR + 4-camera input;
- student grid 0.4 m/cell (96 x 96, the default, baseline) vs 0.2 m/cell (192 x 192, the teacher's own);
- the full DriveAdapter forward+backward ms/sample (training step cost) beside the student alone;
- parameter counts.
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch

from distill.config import DistillConfig
from distill.student.camera import IPMLift, LiftSplat
from distill.student.geometry import BevGrid
from distill.model import build_distill_model
from distill.student.model import StudentBEV, collate_windows
from distill.teacher.model import RoachNet, count_parameters
from schemas import FrameSchema
from schemas.synthetic import synthetic_frame

from benchutil import timed


def sensor_windows(schema: FrameSchema, batch: int) -> list:
    """`batch` copies of one real highway window [-1, 0] at 2 Hz (sensors rendered from highway-env)."""
    # deferred: only the rows on real sensor windows start highway-env; the model rows run on synthetic input
    from datatools.sensors import SensorSuite
    from datatools.sim.scenarios import make_scenario

    sim = make_scenario("highway", seed=1)
    scene = sim.reset()
    suite = SensorSuite(schema.config, seed=0)
    frames = []
    for _ in range(6):
        fr = suite.read(scene, (0.0, 0.0, 0.0))
        fr["ego.velocity"] = np.array([scene.ego.vx, scene.ego.vy], np.float32)
        fr["t_ns"] = np.int64(scene.t_ns)
        frames.append(fr)
        scene = sim.step([0.0, 0.05])
    sim.close()
    return [[frames[0], frames[5]]] * batch


def row(name: str, value: float, base: float, unit: str = "ms") -> str:
    return f"  {name:<46s} {value * 1e3:9.2f} {unit}   x{value / base:5.2f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--student-batch", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    schema = FrameSchema()
    print(f"torch {torch.__version__}, {args.threads} thread(s), median of {args.repeat}")

    teacher = RoachNet(schema.layout).eval()
    frames = [synthetic_frame(schema, "ep", s) for s in range(64)]
    bev = torch.from_numpy(np.stack([f["bev.masks"] for f in frames]))
    meas = torch.from_numpy(np.stack([f["measurements"] for f in frames]))
    with torch.inference_mode():
        t1 = timed(lambda: teacher(bev[:1], meas[:1], return_taps=True), args.repeat * 4)
        t64 = timed(lambda: teacher(bev, meas, return_taps=True), args.repeat) / 64
    print(f"teacher (RoachNet, {count_parameters(teacher):,} params), forward with taps, per frame "
          "(ratio to batch 1)")
    print(row("batch 1", t1, t1))
    print(row("batch 64", t64, t1))

    window = sensor_windows(schema, args.student_batch)
    cfg = DistillConfig()
    sc = cfg.student
    grid = BevGrid.for_layout(schema.layout, sc.bev_res_m, sc.margin_m)
    cams = [c.name for c in schema.config.cameras]
    cam_data = collate_windows(window, [f"camera.{c}.{k}" for c in cams
                                        for k in ("image", "intrinsics", "extrinsics", "distortion")])
    images = torch.stack([cam_data[f"camera.{c}.image"][:, -1] for c in cams], 1)
    calib = {k: torch.stack([cam_data[f"camera.{c}.{k}"][:, -1] for c in cams], 1)
             for k in ("intrinsics", "extrinsics", "distortion")}
    lifts = {f"IPM, heights {list(sc.ipm_heights_m)} m": IPMLift(grid, sc.camera_channels, sc.image_stride,
                                                               sc.ipm_heights_m),
             f"lift-splat, {sc.lss_depth_bins} depth bins": LiftSplat(grid, sc.camera_channels, sc.image_stride,
                                                                     sc.lss_depth_bins, sc.lss_depth_m)}
    print(f"camera lift alone, one frame of 4 cameras, per sample (batch {args.student_batch}; ratio to IPM)")
    base_f = base_fb = None
    for name, lift in lifts.items():
        def fwd():
            with torch.no_grad():
                lift(images, calib)

        tf_ = timed(fwd, args.repeat) / args.student_batch
        tfb = timed(lambda: lift(images, calib).mean().backward(), args.repeat) / args.student_batch
        base_f, base_fb = base_f or tf_, base_fb or tfb
        print(row(f"{name}: forward", tf_, base_f))
        print(row(f"{name}: forward + backward", tfb, base_fb))

    variants = {
        "IPM lift, 0.4 m/cell (default)": cfg.student,
        "lift-splat (24 depth bins), 0.4 m/cell": replace(cfg.student, camera_lift="lss"),
        "IPM lift, 0.2 m/cell (teacher resolution)": replace(cfg.student, bev_res_m=0.2),
        "LiDAR only, 0.4 m/cell": replace(cfg.student, use_cameras=False),
    }
    base = None
    print(f"student forward per sample (batch {args.student_batch}, LiDAR + 4 cameras 160x96, frames [-1, 0]; "
          "ratio to the default)")
    for name, sc in variants.items():
        student = StudentBEV(sc, schema).eval()
        inputs = collate_windows(window, student.fields)
        with torch.inference_mode():
            t = timed(lambda: student(inputs), args.repeat) / args.student_batch
        base = base or t
        print(row(f"{name} [{count_parameters(student):,} params]", t, base))

    model = build_distill_model(cfg, teacher, schema).train()
    inputs = collate_windows(window, model.student.fields)
    inputs["measurements"] = meas[: args.student_batch]
    inputs["route_mask"] = bev[: args.student_batch, schema.layout.route_channel]

    def student_step():
        out = model.student(inputs)
        (out["seg_logits"].mean() + out["raw_feature"].mean()).backward()

    def full_step():
        out = model(inputs)
        (out["alpha"].sum() + sum(v.mean() for v in out["taps"].values()) + out["seg_logits"].mean()).backward()

    ts = timed(student_step, args.repeat) / args.student_batch
    tf = timed(full_step, args.repeat) / args.student_batch
    print(f"training step forward+backward per sample (DriveAdapter recipe, "
          f"{count_parameters(model.drive, trainable_only=True):,} trainable adapter params; ratio to the student)")
    print(row("student alone", ts, ts))
    print(row("student + frozen teacher + adapters", tf, ts))


if __name__ == "__main__":
    main()
