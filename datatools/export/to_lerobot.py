"""A drivekit dataset as a LeRobot v3.0 dataset (the layout LeRobotDataset loads from a local root).

    DST/meta/info.json                         codebase_version v3.0, fps, features, paths
    DST/meta/stats.json                        min / max / mean / std / count of every numeric feature
    DST/meta/tasks.parquet                     one task per scenario ("drive highway", ...)
    DST/meta/episodes/chunk-000/file-000.parquet   episode_index, length, dataset_from/to_index, file refs
    DST/data/chunk-CCC/file-FFF.parquet        one file per episode: every feature + the default columns
    DST/videos/observation.images.<cam>/chunk-CCC/file-FFF.mp4   one H.264 mp4 per episode and camera

Feature mapping: ``action`` <- action.final (throttle, steer, brake), ``observation.state`` <- measurements,
``observation.images.<cam>`` <- camera.<cam>.image (video); every other field keeps its drivekit name (the BEV
masks, the teacher taps and outputs, poses, the route, the calibration, events; strings as strings).
Defaults: ``timestamp`` (seconds: t_ns / 1e9), ``frame_index``, ``episode_index``, ``index``, ``task_index``.

What LeRobot cannot carry exactly: camera frames go through H.264 (lossy; the source jpeg already was), and
float16 fields are widened to float32 (same values). Everything else is bit-exact. Episode facts that LeRobot
has no column for (drivekit episode id, scenario, seed, outcome, route completion, collection start) are kept
as extra ``drivekit/...`` columns of the episodes table.
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import ExportError
from datatools.store import open_dataset

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000  # files per chunk folder, as LeRobot
ACTION_NAMES = ["throttle", "steer", "brake"]
STATE_NAMES = ["prev_throttle", "prev_steer", "prev_brake", "gear", "vx", "vy"]
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
VIDEO_CRF = 16
TIMESTAMP_TOL_S = 1e-4


def feature_map(schema) -> dict[str, str]:
    """drivekit field -> LeRobot feature key."""
    out = {}
    for spec in schema:
        name = spec.name
        if name == "action.final":
            out[name] = "action"
        elif name == "measurements":
            out[name] = "observation.state"
        elif name.startswith("camera.") and name.endswith(".image"):
            out[name] = f"observation.images.{name.split('.')[1]}"
        else:
            out[name] = name
    return out


def _dtype(spec) -> str:
    if spec.dtype == "str":
        return "string"
    if spec.dtype == "float16":
        return "float32"
    return spec.dtype


def _arrow_type(spec) -> pa.DataType:
    base = pa.string() if spec.dtype == "str" else pa.from_numpy_dtype(np.dtype(_dtype(spec)))
    t = base
    for n in reversed(spec.shape):
        t = pa.list_(t, n) if len(spec.shape) == 1 else pa.list_(t)
    return t


def _features(schema, fmap: dict, fps: int) -> dict:
    feats = {}
    for spec in schema:
        key = fmap[spec.name]
        if key.startswith("observation.images."):
            h, w, c = spec.shape
            feats[key] = {"dtype": "video", "shape": [h, w, c], "names": ["height", "width", "channels"],
                          "info": {"video.height": h, "video.width": w, "video.codec": "h264",
                                   "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                   "video.channels": c, "has_audio": False}}
            continue
        names = ACTION_NAMES if key == "action" else STATE_NAMES if key == "observation.state" else None
        feats[key] = {"dtype": _dtype(spec), "shape": list(spec.shape) or [1], "names": names,
                      "drivekit": {"field": spec.name, "unit": spec.unit, "frame": spec.frame,
                                   "description": spec.description, "privileged": spec.privileged}}
    return {**feats, **DEFAULT_FEATURES}


def _stats(values: np.ndarray) -> dict:
    a = np.asarray(values, np.float64)
    return {"min": a.min(0).tolist(), "max": a.max(0).tolist(), "mean": a.mean(0).tolist(),
            "std": a.std(0).tolist(), "count": [int(len(a))]}


class _StatsAccumulator:
    """Running min / max / sum / sum of squares per feature (over frames; images per channel in [0, 1])."""

    def __init__(self):
        self.s: dict[str, dict] = {}

    def add(self, key: str, a: np.ndarray) -> None:  # a: (frames, ...) float64
        st = self.s.get(key)
        part = {"min": a.min(0), "max": a.max(0), "sum": a.sum(0), "sq": (a * a).sum(0), "n": len(a)}
        if st is None:
            self.s[key] = part
            return
        st["min"], st["max"] = np.minimum(st["min"], part["min"]), np.maximum(st["max"], part["max"])
        st["sum"], st["sq"], st["n"] = st["sum"] + part["sum"], st["sq"] + part["sq"], st["n"] + part["n"]

    def result(self) -> dict:
        out = {}
        for k, st in self.s.items():
            mean = st["sum"] / st["n"]
            std = np.sqrt(np.maximum(st["sq"] / st["n"] - mean * mean, 0))
            out[k] = {"min": st["min"].tolist(), "max": st["max"].tolist(), "mean": mean.tolist(),
                      "std": std.tolist(), "count": [int(st["n"])]}
        return out


def _write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    if h % 2 or w % 2:
        raise ExportError(f"{path.parent.parent.name}: {w}x{h} frames cannot be stored as yuv420p video "
                          "(odd size)")
    # every frame a keyframe: exact seeks for any timestamp, as the decoders of LeRobot expect
    with imageio.get_writer(path, fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=1,
                            ffmpeg_log_level="error", quality=None,
                            ffmpeg_params=["-crf", str(VIDEO_CRF), "-g", "1", "-bf", "0"]) as w_:
        for fr in frames:
            w_.append_data(np.ascontiguousarray(fr))


def export_lerobot(root, dst, *, repo_id: str = "drivekit/export", episodes: list[str] | None = None,
                   overwrite: bool = False, block: int = 64) -> dict:
    """Write the dataset at `root` (or the listed episodes) as a LeRobot v3.0 dataset at `dst`."""

    dst = Path(dst)
    if dst.exists() and any(dst.iterdir()):
        if not overwrite:
            raise ExportError(f"{dst} exists and is not empty (pass --overwrite to replace it)")
        shutil.rmtree(dst)
    ds = open_dataset(root)
    schema = ds.schema
    fps_f = float(ds.manifest.fps or 0) if hasattr(ds.manifest, "fps") else 0.0
    fps = int(round(fps_f))
    if fps < 1 or not math.isclose(fps, fps_f, rel_tol=0, abs_tol=1e-6):
        raise ExportError(f"{root}: frame rate {fps_f} Hz is not a whole number; LeRobot needs an integer fps")
    eps = ds.episodes.to_pylist()
    by_id = {e["episode_id"]: e for e in eps}
    wanted = [e["episode_id"] for e in eps] if episodes is None else list(episodes)
    unknown = [e for e in wanted if e not in by_id]
    if unknown:
        raise ExportError(f"{root}: no episode {unknown[0]!r}")
    fmap = feature_map(schema)
    features = _features(schema, fmap, fps)
    video_fields = [n for n, k in fmap.items() if k.startswith("observation.images.")]
    data_fields = [n for n in schema.names if n not in video_fields]
    tasks = sorted({f"drive {by_id[e]['scenario']}" for e in wanted})
    task_index = {t: i for i, t in enumerate(tasks)}
    arrow = pa.schema([(fmap[n], _arrow_type(schema[n])) for n in data_fields] +
                      [("timestamp", pa.float32()), ("frame_index", pa.int64()), ("episode_index", pa.int64()),
                       ("index", pa.int64()), ("task_index", pa.int64())])

    tmp = dst.with_name(f".{dst.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    stats = _StatsAccumulator()
    ep_rows = []
    index = 0
    try:
        for ep_index, ep_id in enumerate(wanted):
            rows = ds.episode_rows(ep_id)
            chunk, file = divmod(ep_index, CHUNK_SIZE)
            ref = f"chunk-{chunk:03d}/file-{file:03d}"
            cols: dict[str, list] = {fmap[n]: [] for n in data_fields}
            videos: dict[str, list] = {n: [] for n in video_fields}
            t_ns = []
            for s in range(0, len(rows), block):
                v = ds.read_fields(schema.names, rows[s:s + block])
                for n in data_fields:
                    cols[fmap[n]].append(v[n])
                for n in video_fields:
                    videos[n].append(v[n])
                t_ns.append(np.asarray(v["t_ns"], np.int64))
            n_frames = len(rows)
            t = np.concatenate(t_ns) / 1e9
            frame_index = np.arange(n_frames)
            if np.abs(t - frame_index / fps).max(initial=0) > TIMESTAMP_TOL_S:
                raise ExportError(f"episode {ep_id}: its frames are not evenly {1 / fps:g} s apart "
                                  "(a trimmed or resampled episode); LeRobot needs one frame every 1/fps")
            table = {}
            for n in data_fields:
                key, spec = fmap[n], schema[n]
                if spec.dtype == "str":
                    vals = [x for part in cols[key] for x in part]
                    table[key] = pa.array(vals, pa.string())
                    continue
                a = np.concatenate(cols[key]).astype(_dtype(spec))
                table[key] = pa.array(a.tolist() if a.ndim > 1 else a, _arrow_type(spec))
                flat = a.reshape(n_frames, -1) if a.ndim > 1 else a.reshape(n_frames, 1)
                if spec.dtype != "bool" and np.prod(spec.shape, dtype=np.int64) <= 4096:
                    stats.add(key, flat.astype(np.float64).reshape((n_frames, *spec.shape) if spec.shape else
                                                                   (n_frames, 1)))
            ti = task_index[f"drive {by_id[ep_id]['scenario']}"]
            table.update({"timestamp": pa.array(t.astype(np.float32)), "frame_index": pa.array(frame_index),
                          "episode_index": pa.array(np.full(n_frames, ep_index)),
                          "index": pa.array(np.arange(index, index + n_frames)),
                          "task_index": pa.array(np.full(n_frames, ti))})
            path = tmp / "data" / f"{ref}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(table, schema=arrow), path)
            row = {"episode_index": ep_index, "tasks": [tasks[ti]], "length": n_frames,
                   "data/chunk_index": chunk, "data/file_index": file,
                   "dataset_from_index": index, "dataset_to_index": index + n_frames}
            for n in video_fields:
                key = fmap[n]
                frames = np.concatenate(videos[n])
                _write_video(tmp / "videos" / key / f"{ref}.mp4", frames, fps)
                stats.add(key, (frames.reshape(n_frames, -1, 3).mean(1) / 255.0).reshape(n_frames, 3, 1, 1))
                row.update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                            f"videos/{key}/from_timestamp": 0.0, f"videos/{key}/to_timestamp": n_frames / fps})
            e = by_id[ep_id]
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                        "drivekit/episode_id": ep_id, "drivekit/scenario": e["scenario"],
                        "drivekit/seed": int(e["seed"]), "drivekit/outcome": e["outcome"],
                        "drivekit/route_completion": float(e["route_completion"]),
                        "drivekit/start_unix_ns": int(e.get("start_unix_ns") or 0)})
            ep_rows.append(row)
            index += n_frames
        _write_meta(tmp, ep_rows, tasks, features, stats.result(), fps, index, repo_id)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(dst, ignore_errors=True)
        tmp.rename(dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"episodes": len(wanted), "frames": index, "videos": len(video_fields), "features": len(features)}


def _write_meta(tmp: Path, ep_rows: list[dict], tasks: list[str], features: dict, stats: dict, fps: int,
                total_frames: int, repo_id: str) -> None:
    meta = tmp / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), meta / "episodes" / "chunk-000" / "file-000.parquet")
    import pandas as pd  # LeRobot reads tasks with pandas: the task string is the frame's index

    pd.DataFrame({"task_index": np.arange(len(tasks), dtype=np.int64)},
                 index=pd.Index(tasks, name="task")).to_parquet(meta / "tasks.parquet")
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": "highway-env car", "total_episodes": len(ep_rows),
            "total_frames": total_frames, "total_tasks": len(tasks), "chunks_size": CHUNK_SIZE,
            "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
            "splits": {"train": f"0:{len(ep_rows)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
            if any(f["dtype"] == "video" for f in features.values()) else None,
            "features": features, "drivekit": {"repo_id": repo_id}}
    (meta / "info.json").write_text(json.dumps(info, indent=2))
    (meta / "stats.json").write_text(json.dumps(stats, indent=2))
