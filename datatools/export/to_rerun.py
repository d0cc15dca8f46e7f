"""A drivekit dataset as a Rerun recording (.rrd): cameras, LiDAR, BEV, route, actions as scalars, the rule
override as a marker.

Entity tree, one subtree per episode (each episode is its own world, as in the MCAP shards)::

    /<episode>/world                    right-handed, z up (ISO 8855 ego axes)
    /<episode>/world/ego                Transform3D: ego.pose (x, y, yaw in the world)
    /<episode>/world/ego/lidar          Points3D (the valid rows of lidar.points), coloured by height
    /<episode>/world/ego/route          LineStrips3D: route.waypoints
    /<episode>/world/ego/objects        Boxes3D: the other vehicles (when the schema has `objects`)
    /<episode>/world/ego/camera/<name>  Transform3D (extrinsics) + Pinhole (intrinsics), image: EncodedImage
    /<episode>/bev                      the colour BEV (`drivekit show`'s palette), PNG
    /<episode>/plots/...                Scalars: speed, action.final / action.teacher, rule_override (markers)
    /<episode>/events                   TextLog: one warning per frame whose action the safety rule changed

Timelines: ``time`` (collection wall clock: episodes.parquet start_unix_ns + t_ns; t_ns alone when the
start was not recorded), ``frame`` (global row) and ``step`` (policy step within the episode).
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from schemas.frame import RULE_IDS

from . import ExportError, require
from datatools.bev.colour import bev_colour
from datatools.store import open_dataset
from schemas.frame import OBJECT_COLUMNS

BLOCK = 32
ACTION_NAMES = ("throttle", "steer", "brake")


def _episode_starts(ds) -> dict[str, int]:
    cols = ds.episodes.column_names
    ids = ds.episodes["episode_id"].to_pylist()
    starts = ds.episodes["start_unix_ns"].to_pylist() if "start_unix_ns" in cols else [0] * len(ids)
    return {e: int(s or 0) for e, s in zip(ids, starts)}  # null: not recorded


def _entity(episode_id: str) -> str:
    return "/" + episode_id.replace("/", "_")


def export_rerun(root, out, *, episodes: list[str] | None = None, overwrite: bool = False) -> dict:
    """Write the dataset at `root` (or the listed episodes) as one Rerun recording at `out`.
    Returns counts: episodes, frames, and the number of entities logged per kind."""
    rr = require("rerun", "rerun")

    out = Path(out)
    if out.exists() and not overwrite:
        raise ExportError(f"{out} already exists (pass --overwrite to replace it)")
    ds = open_dataset(root)
    schema = ds.schema
    starts = _episode_starts(ds)
    wanted = list(starts) if episodes is None else list(episodes)
    unknown = [e for e in wanted if e not in starts]
    if unknown:
        raise ExportError(f"{root}: no episode {unknown[0]!r}")
    cams = [c for c in schema.config.cameras if f"camera.{c.name}.image" in schema]
    logged = ["step", "t_ns", "ego.pose", "lidar.points", "lidar.num_points", "route.waypoints", "objects", "bev.masks",
              "speed", "action.final", "action.teacher", "rule_override", "rule_id"]
    for c in cams:
        logged += [f"camera.{c.name}.{k}" for k in ("image", "intrinsics", "extrinsics")]
    names = [n for n in logged if n in schema]
    has = set(names)

    rec = rr.RecordingStream("drivekit", recording_id=f"drivekit:{Path(str(root)).name}")
    tmp = out.with_name(f".{out.name}.partial")
    rec.save(tmp)
    frames = 0
    try:
        for ep in wanted:
            p = _entity(ep)
            rec.log(f"{p}/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            for cam in cams:
                rec.log(f"{p}/world/ego/camera/{cam.name}", rr.ViewCoordinates.RDF, static=True)
            rec.log(f"{p}/plots/rule_override", rr.SeriesPoints(markers="cross", marker_sizes=4.0), static=True)
            for name in ACTION_NAMES:
                for src in ("final", "teacher"):
                    rec.log(f"{p}/plots/action/{src}/{name}", rr.SeriesLines(names=f"{src} {name}"), static=True)
            rows = ds.episode_rows(ep)
            for s in range(0, len(rows), BLOCK):
                block = rows[s:s + BLOCK]
                v = ds.read_fields(names, block)
                for i, row in enumerate(block):
                    frames += 1
                    rec.set_time("frame", sequence=int(row))
                    rec.set_time("step", sequence=int(v["step"][i]))
                    rec.set_time("time", timestamp=np.datetime64(int(starts[ep]) + int(v["t_ns"][i]), "ns"))
                    _log_frame(rr, rec, p, {k: v[k][i] for k in names}, cams, has, schema, bev_colour)
        rec.flush()
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    rec.disconnect()
    tmp.replace(out)
    return {"episodes": len(wanted), "frames": frames, "cameras": len(cams)}


def _log_frame(rr, rec, p: str, f: dict, cams, has: set, schema, bev_colour) -> None:
    if "ego.pose" in has:
        x, y, yaw = (float(a) for a in f["ego.pose"])
        rec.log(f"{p}/world/ego", rr.Transform3D(translation=[x, y, 0.0],
                                                  rotation=rr.RotationAxisAngle(axis=[0, 0, 1], radians=yaw)))
    if "lidar.points" in has:
        pts = np.asarray(f["lidar.points"], np.float32)
        n = int(f["lidar.num_points"]) if "lidar.num_points" in has else len(pts)
        xyz = pts[:n, :3]
        z = xyz[:, 2] if n else np.zeros(0, np.float32)
        t = np.clip((z - z.min()) / (np.ptp(z) + 1e-6), 0, 1) if n else z
        colours = cv2.applyColorMap((t * 255).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
        rec.log(f"{p}/world/ego/lidar", rr.Points3D(xyz, colors=colours, radii=0.08))
    if "route.waypoints" in has:
        wp = np.asarray(f["route.waypoints"], np.float32)
        rec.log(f"{p}/world/ego/route", rr.LineStrips3D([np.c_[wp, np.full(len(wp), 0.05, np.float32)]],
                                                        colors=[(40, 120, 200)], radii=0.2))
    if "objects" in has:
        _log_objects(rr, rec, p, np.asarray(f["objects"], np.float32))
    for cam in cams:
        e = f"{p}/world/ego/camera/{cam.name}"
        ext = f.get(f"camera.{cam.name}.extrinsics")
        if ext is not None:
            ext = np.asarray(ext, np.float64)
            rec.log(e, rr.Transform3D(translation=ext[:3, 3], mat3x3=ext[:3, :3]))
        k = f.get(f"camera.{cam.name}.intrinsics")
        if k is not None:
            rec.log(e, rr.Pinhole(image_from_camera=np.asarray(k, np.float32), resolution=[cam.width, cam.height]))
        rgb = np.asarray(f[f"camera.{cam.name}.image"], np.uint8)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        rec.log(f"{e}/image", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
    if "bev.masks" in has:
        ok, buf = cv2.imencode(".png", bev_colour(np.asarray(f["bev.masks"], np.uint8), schema))
        rec.log(f"{p}/bev", rr.EncodedImage(contents=buf.tobytes(), media_type="image/png"))
    if "speed" in has:
        rec.log(f"{p}/plots/speed", rr.Scalars(float(f["speed"])))
    for src in ("final", "teacher"):
        if f"action.{src}" in has:
            a = np.asarray(f[f"action.{src}"], np.float64)
            for name, value in zip(ACTION_NAMES, a):
                rec.log(f"{p}/plots/action/{src}/{name}", rr.Scalars(float(value)))
    if "rule_override" in has:
        fired = bool(f["rule_override"])
        rec.log(f"{p}/plots/rule_override", rr.Scalars(1.0 if fired else 0.0))
        if fired:
            why = RULE_IDS.get(int(f.get("rule_id", 0)), "?")
            rec.log(f"{p}/events", rr.TextLog(f"rule override: {why}", level=rr.TextLogLevel.WARN))


def _log_objects(rr, rec, p: str, objs: np.ndarray) -> None:
    c = {n: i for i, n in enumerate(OBJECT_COLUMNS)}
    live = objs[objs[:, c["valid"]] > 0]
    if not len(live):
        rec.log(f"{p}/world/ego/objects", rr.Clear(recursive=False))
        return
    half = np.c_[live[:, c["length"]], live[:, c["width"]], live[:, c["height"]]] / 2
    centres = np.c_[live[:, c["x"]], live[:, c["y"]], half[:, 2]]
    quats = [rr.Quaternion(xyzw=[0.0, 0.0, math.sin(h / 2), math.cos(h / 2)]) for h in live[:, c["heading"]]]
    rec.log(f"{p}/world/ego/objects", rr.Boxes3D(centers=centres, half_sizes=half, quaternions=quats,
                                                  labels=[str(int(i)) for i in live[:, c["id"]]],
                                                  colors=[(40, 180, 40)]))
