"""featurize_dataset: recompute the teacher's features of an existing dataset into a new root.

The teacher reads only what every frame stores, `bev.masks` (lossless) and `measurements`, so features of
another teacher never force a re-collection. Shard by shard and episode by episode, every field is copied
as stored (camera images as their encoded bytes, the rest value for value) except the teacher fields
(taps, alpha, beta, value), which come from `features`. The new manifest records the new teacher's sha256.

datatools never imports distill: the teacher comes in as a callable, e.g. ``TeacherPolicy(path).act_batch``:
``features(bev (B, C, H, W) uint8, measurements (B, 6) float32) -> {"alpha": (B, 2), "beta": (B, 2),
"value": (B,), "taps": {tap: (B, ...)}}``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from schemas import MANIFEST_VERSION, FrameSchema, FrameValueError, SchemaError
from schemas.errors import disk_full, is_disk_full
from schemas.taps import ALL_TAPS

from .writer import finalize_dataset
from .identity import new_dataset_id
from .location import DatasetLocation, remove_path
from .transfer import COPY_BLOCK_ROWS, copy_episode, rewrite_shards
from .lock import LOCK_NAME, holds_root_lock

FeatureFn = Callable[[np.ndarray, np.ndarray], dict]
TEACHER_VALUES = ("teacher.alpha", "teacher.beta", "teacher.value")


@dataclass
class FeaturizeReport:
    src: str
    dst: str
    teacher_sha256: str
    taps: tuple
    shards: int = 0
    episodes: int = 0
    frames: int = 0
    seconds: float = 0.0

    def summary(self) -> str:
        fps = self.frames / self.seconds if self.seconds > 0 else 0.0
        return (f"featurized {self.src} -> {self.dst} with teacher {self.teacher_sha256[:12]}: {self.shards} shards, "
                f"{self.episodes} episodes, {self.frames} frames ({fps:.1f} frames/s), taps {', '.join(self.taps)}")


def default_featurized_root(src: str, teacher_sha256: str) -> str:
    """Where `drivekit featurize ROOT` writes without --out: beside ROOT, named after the teacher."""
    return f"{str(src).rstrip('/')}-teacher-{teacher_sha256[:12]}"


def featurized_schema(schema: FrameSchema, taps: tuple[str, ...] = ALL_TAPS) -> FrameSchema:
    """The source schema with teacher taps `taps` (every other field unchanged)."""
    return FrameSchema(schema.config.with_(taps=tuple(taps)))


def _teacher_fields(out: dict, schema: FrameSchema, n: int) -> dict[str, np.ndarray]:
    """The callable's answer as frame fields, checked against the schema (shape, finite)."""
    try:
        vals = {"teacher.alpha": out["alpha"], "teacher.beta": out["beta"], "teacher.value": out["value"],
                **{f"teacher.{t}": out["taps"][t] for t in schema.config.taps}}
    except KeyError as e:
        raise FrameValueError(f"the teacher gave no {e.args[0]!r}; featurize needs alpha, beta, value and every "
                              f"tap of {', '.join(schema.config.taps)}") from None
    res = {}
    for name, v in vals.items():
        v = np.asarray(v, dtype=np.float32)
        spec = schema[name]
        if v.shape != (n, *spec.shape):
            raise FrameValueError(f"teacher field {name!r} has shape {v.shape[1:]}, the schema says {spec.shape}")
        if not np.isfinite(v).all():
            raise FrameValueError(f"teacher field {name!r} holds NaN/inf; the checkpoint is not usable")
        res[name] = v
    return res


@holds_root_lock("featurize", "dst")
def featurize_dataset(src, dst, features: FeatureFn, teacher_sha256: str, teacher_info: dict | None = None, *,
                      taps: tuple[str, ...] = ALL_TAPS, block: int = COPY_BLOCK_ROWS,
                      progress: Callable[[int], None] | None = None) -> FeaturizeReport:
    """Write `dst`: `src` with every teacher field recomputed by `features`; `progress(frames)` after each block."""
    t0 = time.perf_counter()
    s_loc, d_loc = DatasetLocation(src), DatasetLocation(dst)
    if s_loc.url.rstrip("/") == d_loc.url.rstrip("/"):
        raise SchemaError(f"featurize writes a new dataset; --out must differ from {src}")
    m = s_loc.read_manifest()
    src_schema = m.frame_schema
    schema = featurized_schema(src_schema, taps)
    # a folder that holds nothing but this call's lock (the lock made it) holds nothing of anyone else's
    created = d_loc.is_local and (not d_loc.local_root.exists()
                                  or all(p.name.startswith(LOCK_NAME) for p in d_loc.local_root.iterdir()))
    d_loc.prepare_destination("featurize", shown=dst)
    teacher = {**(teacher_info or {}), "sha256": teacher_sha256, "featurized_from": s_loc.url}
    d_loc.write_manifest(replace(m, schema=schema.to_dict(), teacher_sha256=teacher_sha256, teacher=teacher,
                                 counts={"episodes": 0, "frames": 0, "shards": 0}, version=MANIFEST_VERSION,
                                 stats={}, dataset_id=new_dataset_id()))  # a new dataset: its own id
    rep = FeaturizeReport(s_loc.url, d_loc.url, teacher_sha256, tuple(taps))
    copied = [n for n in src_schema.names if not n.startswith("teacher.")]

    def with_features(vals: dict) -> dict:
        bev = np.ascontiguousarray(np.asarray(vals["bev.masks"]))
        meas = np.asarray(vals["measurements"], dtype=np.float32)
        return {**{k: vals[k] for k in copied}, **_teacher_fields(features(bev, meas), schema, len(bev))}

    def per_episode(reader, rec, writer):
        copy_episode(reader, rec, writer, src_schema, block, transform=with_features, on_block=progress)
        rep.frames += rec.num_frames

    try:
        infos = rewrite_shards(s_loc, d_loc, src_schema, schema, m.format, per_episode)
        rep.shards = len(infos)
        rep.episodes = sum(len(i.episodes) for i in infos)
        finalize_dataset(d_loc.url)
    except BaseException as e:
        if created:  # leave no half dataset behind (the lock, and the folder it made, go when it is released)
            for p in d_loc.local_root.iterdir():
                if not p.name.startswith(LOCK_NAME):
                    remove_path(p)
        if is_disk_full(e):
            raise disk_full("featurize", e, (f"removed the unfinished {d_loc.url}" if created else
                                             f"{d_loc.url} holds an unfinished dataset (delete it)")
                            + f"; the source {s_loc.url} is untouched") from None
        raise
    rep.seconds = time.perf_counter() - t0
    return rep
