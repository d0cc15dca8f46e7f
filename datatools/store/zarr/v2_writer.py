"""Zarr shards, format version 2: the writer (see v2_layout for the layout).

The writer encodes each frame's inner chunks as the frame arrives and writes an outer chunk file whole, with
its shard index, when it is full and at every episode end (a partial file is rewritten when later frames
complete it; each file write is atomic), so a killed writer leaves a temp shard whose complete episodes
`salvage_zarr_shard` recovers. It also accumulates per-field statistics (datatools.store.stats) into the
group attributes.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BytesCodec, Crc32cCodec, ZstdCodec

from schemas import FieldSpec, FrameSchema, FrameValueError, SchemaError

from ..base import IMAGE_CODECS, EncodedImage, EpisodeMeta, EpisodeOutcome, EpisodeRecord, ShardInfo
from ..images import decode_image, encode_image
from ..location import remove_path
from ..stats import ShardStats
from .common import ATTR_KEY, FORMAT, SHARD_VERSION_V2, WriterCommon, extensions_ok, gather, read_json
from .v2_layout import (LENGTH_SUFFIX, V2_BLOCK_ROWS, ArrayPlan, atomic_write, build_outer, chunk_key, encode_inner,
                        plan_schema, read_outer_chunks)


class _Column:
    """One array: the encoded inner chunks of its current outer chunk."""

    def __init__(self, plan: ArrayPlan, dir: Path):
        self.plan, self.dir = plan, dir
        self.outer = 0
        self.chunks: list[bytes] = []  # inner chunks of rows [outer * R, outer * R + len)
        self.written = 0  # leading chunks already in the outer file

    def path(self, outer: int) -> Path:
        return self.dir / chunk_key(self.plan, outer)

    def flush(self) -> None:
        if self.written == len(self.chunks):
            return
        R = self.plan.outer_rows
        atomic_write(self.path(self.outer), build_outer(self.chunks + [None] * (R - len(self.chunks)), R))
        self.written = len(self.chunks)
        if len(self.chunks) == R:
            self.outer, self.chunks, self.written = self.outer + 1, [], 0

    def append(self, chunk: bytes) -> None:
        self.chunks.append(chunk)
        if len(self.chunks) == self.plan.outer_rows:
            self.flush()

    def truncate(self, row: int) -> None:
        """Forget rows >= row (abort_episode): the outer file holding `row` is read back when it was written
        whole, and later files (rows of the dropped episode only) are removed."""
        R = self.plan.outer_rows
        o = row // R
        if o < self.outer:
            self.chunks = [c for c in read_outer_chunks(self.path(o), R)[: row - o * R]]
            for later in range(o + 1, self.outer + 1):
                self.path(later).unlink(missing_ok=True)
            self.outer = o
        else:
            del self.chunks[row - o * R:]
        self.written = 0  # the file may hold dropped rows: rewrite it at the next flush
        if not self.chunks:
            self.path(o).unlink(missing_ok=True)


class ZarrShardWriterV2(WriterCommon):
    """Writes whole episodes into `shards_dir/.tmp-<uuid>-<shard_id>`; commit() renames it into place."""

    def __init__(self, shards_dir, shard_id: str, schema: FrameSchema, *, jpeg_quality: int | None = None,
                 png_compression: int = 3, stats: bool = True, identity: dict | None = None):
        self.identity = dict(identity or {})  # the dataset's id and schema hash (datatools.store.identity)
        self._place(shards_dir, shard_id, schema, jpeg_quality, png_compression)
        self.plans = plan_schema(schema)
        try:
            group = zarr.open_group(zarr.storage.LocalStore(self.path), mode="w-")
            with extensions_ok():
                gather(group._async_group.create_array(
                    p.name, shape=(0,) + p.frame_shape, chunks=(1,) + p.frame_shape,
                    shards=(p.outer_rows,) + p.frame_shape, dtype=p.dtype, fill_value=0,
                    attributes={ATTR_KEY: self._array_attrs(p)}, serializer=BytesCodec(),
                    compressors=([ZstdCodec(level=p.level)] if p.level is not None else []) + [Crc32cCodec()])
                    for p in self.plans.values())
            self._cols = {name: _Column(p, self.path / name) for name, p in self.plans.items()}
            self._by_field: dict[str, list[_Column]] = {}
            for c in self._cols.values():
                self._by_field.setdefault(c.plan.field, []).append(c)
            self._categories: dict[str, dict[str, int]] = {s.name: {} for s in schema if s.dtype == "str"}
            self._cat_committed: dict[str, int] = {}
            self._stats = ShardStats(schema) if stats else None
            self._ep_stats = None
            self._start_empty()
        except BaseException:  # e.g. the disk filled up while creating the arrays
            shutil.rmtree(self.path, ignore_errors=True)
            raise

    def _array_attrs(self, p: ArrayPlan) -> dict:
        spec = self.schema[p.field]
        d = {"field": p.field, "role": p.role, "dtype": spec.dtype, "codec": spec.codec, "lossy_tol": spec.lossy_tol,
             "unit": spec.unit, "frame": spec.frame}
        if p.role == "image":
            d["image_shape"] = list(spec.shape)
            d["note"] = f"encoded {spec.codec} bytes: row[:{p.field}{LENGTH_SUFFIX}[i]]"
            if spec.codec == "jpeg":
                d["jpeg_quality"] = self.jpeg_quality
        if p.role == "code":
            d["note"] = f"codes into the group attribute {ATTR_KEY}.categories.{p.field}"
        return d

    def _write_attrs(self, complete: bool) -> None:
        meta = {"shard_version": SHARD_VERSION_V2, "format": FORMAT, "complete": complete,
                "num_frames": self._ep_start, "schema": self.schema.to_dict(),
                "episodes": [r.to_dict() for r in self._records],
                "categories": {k: list(v) for k, v in self._categories.items()},
                "arrays": {name: p.to_dict() for name, p in self.plans.items()}, "block_rows": V2_BLOCK_ROWS}
        if self._stats is not None:
            meta["stats"] = self._stats.to_dict()
        if self.identity:
            meta["dataset"] = self.identity
        p = self.path / "zarr.json"
        doc = read_json(p)
        doc.setdefault("attributes", {})[ATTR_KEY] = meta
        atomic_write(p, json.dumps(doc).encode())

    # ---------------------------------------------------------------- protocol
    def begin_episode(self, meta: EpisodeMeta) -> None:
        self._begin(meta)
        self._ep_stats = self._stats.fork() if self._stats is not None else None

    def _encode(self, spec: FieldSpec, value) -> list[tuple[_Column, bytes]]:
        cols = self._by_field[spec.name]
        if spec.codec in IMAGE_CODECS:
            if value is None:
                data = b""
            elif isinstance(value, EncodedImage):
                data = value.data if value.codec == spec.codec else encode_image(
                    decode_image(value.data, spec.shape), spec.codec, self.jpeg_quality, self.png_compression)
            else:
                data = encode_image(np.asarray(value, np.uint8), spec.codec, self.jpeg_quality, self.png_compression)
            slot = cols[0].plan.frame_shape[0]
            if len(data) > slot:
                raise FrameValueError(f"field {spec.name!r}: encoded image of {len(data)} bytes exceeds its "
                                      f"{slot}-byte slot")
            buf = np.zeros(slot, np.uint8)
            buf[:len(data)] = np.frombuffer(data, np.uint8)
            return [(cols[0], encode_inner(cols[0].plan, buf)),
                    (cols[1], encode_inner(cols[1].plan, np.int32(len(data))))]
        if spec.dtype == "str":
            s = "" if value is None else str(value)
            codes = self._categories[spec.name]
            code = codes.setdefault(s, len(codes))
            return [(cols[0], encode_inner(cols[0].plan, np.int32(code)))]
        plan = cols[0].plan
        if value is None:
            arr = np.zeros(plan.frame_shape, plan.dtype)
        else:
            with np.errstate(over="ignore"):  # overflow is checked just below, with a clearer message
                arr = np.asarray(value, dtype=plan.dtype)
            if spec.codec == "f16" and not np.isfinite(arr).all() and np.isfinite(np.asarray(value)).all():
                raise FrameValueError(f"field {spec.name!r} exceeds the float16 range (|x| > 65504); "
                                      "store features with feature_codec='raw'")
            if arr.shape != plan.frame_shape:
                raise FrameValueError(f"field {spec.name!r} has shape {arr.shape}, schema says {plan.frame_shape}")
        return [(cols[0], encode_inner(plan, arr))]

    def write_frame(self, frame: dict) -> None:
        if self._open is None:
            raise SchemaError("write_frame called outside an episode (begin_episode first)")
        # encode every field before buffering any, so a bad value leaves the shard as it was
        encoded = [e for spec in self.schema for e in self._encode(spec, frame.get(spec.name))]
        if self._ep_stats is not None:
            self._ep_stats.add_frame(frame)
        for col, chunk in encoded:
            col.append(chunk)
        self._n += 1

    def end_episode(self, outcome: EpisodeOutcome) -> EpisodeRecord:
        if self._open is None:
            raise SchemaError("end_episode called with no open episode")
        for col in self._cols.values():
            col.flush()
        self._cat_committed = {k: len(v) for k, v in self._categories.items()}
        if self._ep_stats is not None:
            self._stats = self._ep_stats
        return self._record_episode(outcome)

    def abort_episode(self) -> None:
        """Drop the open episode's frames; the shard is as it was after the last end_episode."""
        if self._open is None:
            return
        for col in self._cols.values():
            col.truncate(self._ep_start)
        for name, codes in self._categories.items():  # codes first used by the dropped episode
            self._categories[name] = {k: v for k, v in codes.items() if v < self._cat_committed.get(name, 0)}
        self._n = self._ep_start
        self._open = None
        self._ep_stats = None

    def commit(self) -> ShardInfo:
        if self._open is not None:
            raise SchemaError(f"episode {self._open.episode_id!r} is still open; end or abort it before commit")
        for col in self._cols.values():
            col.flush()
            cdir, last = col.dir / "c", -(-self._n // col.plan.outer_rows)
            for c in (os.listdir(cdir) if cdir.is_dir() else []):  # files of aborted frames past the end
                if c.isdigit() and int(c) >= last:
                    remove_path(cdir / c)
        for name, p in self.plans.items():  # the final shape, in each array's zarr.json
            path = self.path / name / "zarr.json"
            doc = read_json(path)
            doc["shape"] = [self._n] + list(p.frame_shape)
            atomic_write(path, json.dumps(doc, indent=2).encode())
        self._write_attrs(complete=True)
        os.rename(self.path, self.final_path)
        self._done = True
        return ShardInfo(self.shard_id, FORMAT, self._n, self.nbytes, list(self._records))
