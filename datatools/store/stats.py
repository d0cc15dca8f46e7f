"""Per-field statistics for normalisation: count, mean, std, min, max (and BEV channel occupancy).

Statistics are kept per channel or per element, as a model normalises its inputs:
  scalar fields                     one value
  fields of <= 64 values            per element (shape kept: measurements, velocity, actions, K matrices)
  images (H, W, 3)                  per colour channel (RGB)
  channel-first rasters (C, H, W)   per channel: BEV masks (with `occupancy`, the fraction of pixels set)
                                    and the teacher's conv taps
  lidar.points (P, 5)               per column, over the valid rows only (< lidar.num_points)
  anything else                     per entry of the last axis
Booleans count as 0/1 (their mean is the fraction true). Strings have no statistics.

Accumulators hold sums, so they merge exactly across frames, episodes and shards: the v2 Zarr writer
accumulates one per shard as frames arrive (stored in the shard's attributes), and `finalize_dataset` merges
the shards' (reading a shard that has none: a v1 Zarr or an MCAP shard) into dataset.json `stats.fields`.
"""
from __future__ import annotations

import copy
import math

import numpy as np

from schemas import FrameSchema
from schemas.frame import FieldSpec

from .base import IMAGE_CODECS, EncodedImage, ShardReader
from .images import decode_image

SMALL_FIELD_VALUES = 64


def _layout(spec: FieldSpec) -> str:
    if spec.shape == ():
        return "scalar"
    if spec.codec in IMAGE_CODECS:
        return "channel"
    if spec.name == "lidar.points":
        return "column"
    if len(spec.shape) == 3:
        return "channel_first"
    if math.prod(spec.shape) <= SMALL_FIELD_VALUES:
        return "element"
    return "last_axis"


def _as_channels(layout: str, a: np.ndarray, frame: dict) -> np.ndarray:
    """The values of one frame as a C-contiguous (channels, samples) array: every reduction below then reads
    memory in order (reducing an (N, 3) image or an (N, 5) point cloud along N directly is 10x slower)."""
    if layout == "scalar":
        return a.reshape(1, 1)
    if layout == "column":
        k = frame.get("lidar.num_points")
        k = a.shape[0] if k is None else int(np.clip(int(np.asarray(k)), 0, a.shape[0]))
        return np.ascontiguousarray(a[:k].T)
    if layout == "channel_first":
        return np.ascontiguousarray(a.reshape(a.shape[0], -1))
    if layout == "element":
        return a.reshape(-1, 1)
    return np.ascontiguousarray(a.reshape(-1, a.shape[-1]).T)  # "channel" (H, W, 3) and "last_axis"


def _moments(v: np.ndarray) -> tuple:
    """(sum, sum of squares, min, max) per row of a (channels, samples) array, as float64 and exactly as a
    float64 pass gives them. Booleans and uint8 (masks, images) are summed as integers (exact), without a float64
    copy; min and max of those are taken in the stored dtype (exact in float64)."""
    if v.dtype == np.bool_:
        v = v.view(np.uint8)
    if v.dtype == np.uint8:
        lo, hi = v.min(1), v.max(1)
        if int(hi.max()) <= 1:  # 0/1 (every mask): the sum and the sum of squares are the nonzero count
            s = ss = _nonzero_per_row(v)
        else:  # 255**2 still fits in uint16
            s, ss = v.sum(1, dtype=np.int64), np.square(v, dtype=np.uint16).sum(1, dtype=np.int64)
        return s.astype(np.float64), ss.astype(np.float64), lo.astype(np.float64), hi.astype(np.float64)
    f = v.astype(np.float64)
    return f.sum(1), np.einsum("ij,ij->i", f, f), f.min(1), f.max(1)


def _nonzero_per_row(v: np.ndarray) -> np.ndarray:
    # row by row: count_nonzero of a whole contiguous row is several times faster than with axis=1
    return np.array([np.count_nonzero(row) for row in v], np.int64)


class _Acc:
    def __init__(self, spec: FieldSpec):
        self.spec = spec
        self.layout = _layout(spec)
        self.occupancy = spec.codec == "mask"
        self.frames = 0
        self.count = self.sum = self.sumsq = self.min = self.max = self.nonzero = None

    def add(self, a: np.ndarray, frame: dict) -> None:
        v = _as_channels(self.layout, a, frame)
        self.frames += 1
        if v.shape[1] == 0:
            return
        s, ss, lo, hi = _moments(v)
        n = np.full(v.shape[0], v.shape[1], np.int64)
        nz = _nonzero_per_row(v) if self.occupancy else None
        if self.count is None:
            self.count, self.sum, self.sumsq, self.min, self.max, self.nonzero = n, s, ss, lo, hi, nz
            return
        self.count = self.count + n
        self.sum, self.sumsq = self.sum + s, self.sumsq + ss
        self.min, self.max = np.minimum(self.min, lo), np.maximum(self.max, hi)
        if self.occupancy:
            self.nonzero = self.nonzero + nz

    def to_dict(self) -> dict:
        d = {"layout": self.layout, "frames": self.frames}
        if self.count is not None:
            d.update(count=self.count.tolist(), sum=self.sum.tolist(), sumsq=self.sumsq.tolist(),
                     min=self.min.tolist(), max=self.max.tolist())
            if self.nonzero is not None:
                d["nonzero"] = self.nonzero.tolist()
        return d

    def merge_dict(self, d: dict) -> None:
        self.frames += int(d.get("frames", 0))
        if "count" not in d:
            return
        arr = {k: np.asarray(d[k], np.float64) for k in ("sum", "sumsq", "min", "max")}
        cnt = np.asarray(d["count"], np.int64)
        if self.count is None:
            self.count, self.sum, self.sumsq, self.min, self.max = cnt, arr["sum"], arr["sumsq"], arr["min"], arr["max"]
            self.nonzero = np.asarray(d["nonzero"], np.int64) if "nonzero" in d else None
            return
        self.count = self.count + cnt
        self.sum, self.sumsq = self.sum + arr["sum"], self.sumsq + arr["sumsq"]
        self.min, self.max = np.minimum(self.min, arr["min"]), np.maximum(self.max, arr["max"])
        if self.nonzero is not None and "nonzero" in d:
            self.nonzero = self.nonzero + np.asarray(d["nonzero"], np.int64)

    def summary(self) -> dict:
        """count/mean/std/min/max (per channel or element: lists; shaped like the field for `element`)."""
        out = {"per": self.layout, "frames": self.frames}
        if self.count is None:
            return {**out, "count": 0}
        cnt = np.maximum(self.count, 1)
        mean = self.sum / cnt
        std = np.sqrt(np.maximum(self.sumsq / cnt - mean * mean, 0.0))

        def shaped(x, cast=float):
            x = x.reshape(self.spec.shape) if self.layout == "element" else x
            v = np.asarray(x).tolist()
            return cast(v[0]) if self.layout == "scalar" else v
        out.update(count=shaped(self.count, int), mean=shaped(mean), std=shaped(std), min=shaped(self.min),
                   max=shaped(self.max))
        if self.nonzero is not None:
            out["occupancy"] = (self.nonzero / cnt).tolist()
        return out


class ShardStats:
    """Accumulators for every numeric field of a schema."""

    def __init__(self, schema: FrameSchema):
        self.schema = schema
        self.acc = {s.name: _Acc(s) for s in schema if s.dtype != "str"}

    def fork(self) -> "ShardStats":
        return copy.deepcopy(self)

    def add_frame(self, frame: dict) -> None:
        for name, acc in self.acc.items():
            v = frame.get(name)
            if v is None:
                continue
            if isinstance(v, EncodedImage):
                if not v.data:
                    continue
                v = decode_image(v.data, acc.spec.shape)
            acc.add(np.asarray(v), frame)

    def add_block(self, cols: dict, n: int) -> None:
        for i in range(n):
            self.add_frame({k: v[i] for k, v in cols.items()})

    def merge(self, d: dict) -> None:
        for name, fd in d.items():
            if name in self.acc:
                self.acc[name].merge_dict(fd)

    def to_dict(self) -> dict:
        return {name: acc.to_dict() for name, acc in self.acc.items()}

    def summary(self) -> dict:
        return {name: acc.summary() for name, acc in self.acc.items()}


STATS_BLOCK_ROWS = 64


def shard_stats(reader: ShardReader, schema: FrameSchema) -> dict:
    """The accumulators of one shard: stored by the v2 writer, else computed in a streaming pass."""
    stored = reader.stats
    if isinstance(stored, dict) and stored:
        return stored
    acc = ShardStats(schema)
    names = [s.name for s in schema if s.dtype != "str"]
    for start in range(0, reader.num_frames, STATS_BLOCK_ROWS):
        rows = np.arange(start, min(start + STATS_BLOCK_ROWS, reader.num_frames))
        acc.add_block(reader.read_fields(names, rows), len(rows))
    return acc.to_dict()
