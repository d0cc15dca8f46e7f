"""Zarr v3 shards, format version 2: core data types and the v3 sharding codec, one frame per inner chunk.

A drivekit shard is one Zarr v3 group holding one array per field with a leading frame axis. Every array
uses only what the Zarr v3 core spec defines, so any v3 client (zarr-python, tensorstore, zarrita) reads it:

  data types   bool, int8..int64, uint8, float16/32/64 (no variable-length bytes or strings)
  codecs       `sharding_indexed` (index at the end, itself crc32c-checked) around `bytes` + optional
               `zstd` + `crc32c` for every inner chunk
  chunking     inner chunk = ONE frame, for every field; an outer chunk (one file per field per block of
               frames) holds `outer_rows` inner chunks: 64 for fields of >= 4 KiB per frame, 256 for small
               ones. A uniform random read therefore decodes only the frames it asks for, and a damaged
               inner chunk costs only its frame.

Per field (chosen by measurement, see bench/storage.py and docs/format-v2.md):
  images (jpeg/png)  the encoded image in a fixed-size uint8 slot per frame (the slot is the raw image size
                     plus margin; the zero padding after the image costs ~20 bytes under zstd), and an int32
                     `<field>.length` array with the image's byte count. Rendered camera frames carry sensor
                     noise: JPEG q90 stores them in 3 KiB, the best lossless standard codec (blosc zstd-5
                     shuffle) needs 27 KiB and zstd-1 32 KiB, so the images stay JPEG; an outside client
                     reads `slot[:length]` and hands it to any JPEG decoder.
  strings            int32 codes into `categories[field]` in the group attributes (episode_id)
  f16 features       float16, zstd level 1;  masks: uint8, zstd level 3;  other >= 256 B/frame: zstd 1
  small fields       no compression (a zstd frame is larger than 4-byte data), crc32c only

The writer encodes each frame's inner chunks as the frame arrives (in the collector's writer process) and
writes an outer chunk file whole, with its shard index, when it is full and at every episode end (a partial
file is rewritten when later frames complete it; each file write is atomic), so a killed writer leaves a temp
shard whose complete episodes `salvage_zarr_shard` recovers. Writing inner chunks directly is ~100x faster than
zarr-python's sharded writes (about 2 ms per inner chunk); tests read every array back with zarr-python and
tensorstore. The writer also accumulates per-field statistics (datatools.store.stats) into the attributes.

The reader parses the group's zarr.json once, caches each outer chunk's index, and reads and decodes exactly
the inner chunks asked for (pread + zstd + crc32c), without zarr's event loop. Version-1 shards (zarr_shard_v1)
are read and written by their own classes; `open_zarr_shard` picks by the shard's recorded version.
"""
from __future__ import annotations

import functools
import json
import math
import os
import shutil
import struct
import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import crc32c as _crc
import numpy as np
import zarr
from numcodecs import Zstd
from zarr.codecs import BytesCodec, Crc32cCodec, ZstdCodec

from schemas import CorruptShardError, FieldSpec, FrameSchema, FrameValueError, SchemaError, UnknownVersionError

from . import zarr_shard_v1 as v1
from .base import IMAGE_CODECS, EncodedImage, EpisodeMeta, EpisodeOutcome, EpisodeRecord, ShardInfo
from .formats import tmp_name
from .location import remove_path
from .stats import ShardStats
from .transfer import copy_episode
from .values import alloc_output, check_field_list, consecutive, copy_into
from .zarr_shard_v1 import ATTR_KEY, _extensions_ok, _gather, decode_image, encode_image

FORMAT = "zarr"
SHARD_VERSION_V2 = 2
READABLE_SHARD_VERSIONS = (1, SHARD_VERSION_V2)
BIG_FRAME_BYTES = 4096  # fields with at least this much per frame get BIG_OUTER_ROWS frames per file
BIG_OUTER_ROWS = 64
SMALL_OUTER_ROWS = 256  # the shard index costs 16 bytes per row of a file, used or not
COMPRESS_FROM_BYTES = 256  # smaller frames are stored uncompressed (crc32c only)
V2_BLOCK_ROWS = 16  # what ChunkBatchSampler groups by: consecutive frames share outer chunk files
CACHE_BYTES_PER_FIELD = 4 << 20
MAX_OPEN_FILES = 256  # outer chunk files the readers of a process keep open (see _OpenFiles)
EMPTY = (1 << 64) - 1  # sharding index entry of an inner chunk that is not stored
LENGTH_SUFFIX = ".length"

_ZSTD: dict[int, Zstd] = {}


def _zstd(level: int) -> Zstd:
    return _ZSTD.setdefault(level, Zstd(level=level))


# ------------------------------------------------------------------------------------------ array plan
@dataclass(frozen=True)
class ArrayPlan:
    """One stored array: which field it serves and how its frames are encoded."""

    name: str  # array name in the group
    field: str  # schema field
    role: str  # "value" | "image" | "length" | "code"
    dtype: str
    frame_shape: tuple[int, ...]
    level: int | None  # zstd level, None: uncompressed
    outer_rows: int

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype).newbyteorder("<")

    @property
    def frame_nbytes(self) -> int:
        return math.prod(self.frame_shape) * np.dtype(self.dtype).itemsize

    def to_dict(self) -> dict:
        return {"field": self.field, "role": self.role, "dtype": self.dtype, "frame_shape": list(self.frame_shape),
                "level": self.level, "outer_rows": self.outer_rows}

    @staticmethod
    def from_dict(name: str, d: dict) -> "ArrayPlan":
        return ArrayPlan(name, d["field"], d["role"], d["dtype"], tuple(d["frame_shape"]), d["level"], d["outer_rows"])


def image_slot_bytes(shape: tuple[int, ...]) -> int:
    """Bytes of the per-frame slot holding an encoded image: the raw size plus margin (a JPEG or PNG of
    noise can exceed the raw size by a little)."""
    raw = math.prod(shape)
    return raw + raw // 8 + 4096


def _outer_rows(frame_nbytes: int) -> int:
    return BIG_OUTER_ROWS if frame_nbytes >= BIG_FRAME_BYTES else SMALL_OUTER_ROWS


def _value_level(spec: FieldSpec, nbytes: int) -> int | None:
    if nbytes < COMPRESS_FROM_BYTES:
        return None
    return 3 if spec.codec == "mask" else 1


def plan_arrays(spec: FieldSpec) -> list[ArrayPlan]:
    if spec.codec in IMAGE_CODECS:
        slot = image_slot_bytes(spec.shape)
        return [ArrayPlan(spec.name, spec.name, "image", "uint8", (slot,), 1, _outer_rows(slot)),
                ArrayPlan(spec.name + LENGTH_SUFFIX, spec.name, "length", "int32", (), None, SMALL_OUTER_ROWS)]
    if spec.dtype == "str":
        return [ArrayPlan(spec.name, spec.name, "code", "int32", (), None, SMALL_OUTER_ROWS)]
    dtype = "float16" if spec.codec == "f16" else spec.dtype
    nbytes = math.prod(spec.shape) * np.dtype(dtype).itemsize
    return [ArrayPlan(spec.name, spec.name, "value", dtype, tuple(spec.shape), _value_level(spec, nbytes),
                      _outer_rows(nbytes))]


def plan_schema(schema: FrameSchema) -> dict[str, ArrayPlan]:
    out = {}
    for spec in schema:
        for p in plan_arrays(spec):
            if p.name in out or (p.name != spec.name and p.name in schema):
                raise SchemaError(f"field {spec.name!r}: array name {p.name!r} is taken")
            out[p.name] = p
    return out


def encode_inner(plan: ArrayPlan, value: np.ndarray) -> bytes:
    """One inner chunk as the sharding codec stores it: bytes (little endian, C order), zstd, crc32c."""
    b = np.ascontiguousarray(value, dtype=plan.np_dtype).tobytes()
    if plan.level is not None:
        b = _zstd(plan.level).encode(b)
    return b + struct.pack("<I", _crc.crc32c(b))


def decode_inner(plan: ArrayPlan, data: bytes) -> np.ndarray:
    if len(data) < 4 or struct.unpack("<I", data[-4:])[0] != _crc.crc32c(data[:-4]):
        raise ValueError("crc32c mismatch")
    b = data[:-4]
    if plan.level is not None:
        b = _zstd(plan.level).decode(b)
    a = np.frombuffer(b, dtype=plan.np_dtype)
    if a.size != math.prod(plan.frame_shape):
        raise ValueError(f"decodes to {a.size} values, expected {math.prod(plan.frame_shape)}")
    return a.reshape(plan.frame_shape)


def chunk_key(plan: ArrayPlan, outer: int) -> str:
    return "c/" + "/".join([str(outer)] + ["0"] * len(plan.frame_shape))


def build_outer(chunks: list[bytes | None], n_inner: int) -> bytes:
    """An outer chunk file: the inner chunks back to back, then the index (offset, nbytes per inner chunk,
    little-endian uint64; EMPTY for one not stored) and the index's crc32c."""
    index = np.full((n_inner, 2), EMPTY, dtype="<u8")
    pos = 0
    for i, c in enumerate(chunks):
        if c is not None:
            index[i] = (pos, len(c))
            pos += len(c)
    idx = index.tobytes()
    return b"".join(c for c in chunks if c is not None) + idx + struct.pack("<I", _crc.crc32c(idx))


def parse_index(tail: bytes, n_inner: int, file_size: int) -> np.ndarray:
    """The (n_inner, 2) index from the last 16 * n_inner + 4 bytes of an outer chunk file."""
    idx, crc = tail[:-4], tail[-4:]
    if len(tail) != 16 * n_inner + 4 or struct.unpack("<I", crc)[0] != _crc.crc32c(idx):
        raise ValueError("shard index damaged (crc32c mismatch)")
    index = np.frombuffer(idx, dtype="<u8").reshape(n_inner, 2)
    stored = index[:, 0] != EMPTY
    if np.any(index[stored, 0] + index[stored, 1] > file_size - len(tail)):
        raise ValueError("shard index points past the data")
    return index


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _dir_nbytes(path: Path) -> int:
    return v1._dir_nbytes(path)


def _read_json(path: Path) -> dict:
    return json.loads(path.read_bytes())


# ------------------------------------------------------------------------------------------ writer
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
        _atomic_write(self.path(self.outer), build_outer(self.chunks + [None] * (R - len(self.chunks)), R))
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


def read_outer_chunks(path: Path, n_inner: int) -> list[bytes | None]:
    raw = path.read_bytes()
    tail = 16 * n_inner + 4
    index = parse_index(raw[-tail:], n_inner, len(raw))
    return [None if o == EMPTY else raw[int(o):int(o) + int(n)] for o, n in index]


class ZarrShardWriterV2:
    """Writes whole episodes into `shards_dir/.tmp-<uuid>-<shard_id>`; commit() renames it into place."""

    format = FORMAT

    def __init__(self, shards_dir, shard_id: str, schema: FrameSchema, *, jpeg_quality: int | None = None,
                 png_compression: int = 3, stats: bool = True, identity: dict | None = None):
        self.identity = dict(identity or {})  # the dataset's id and schema hash (datatools.store.identity)
        self.shards_dir = Path(shards_dir)
        self.shard_id = shard_id
        self.schema = schema
        self.final_path = self.shards_dir / shard_id
        if self.final_path.exists():
            raise SchemaError(f"shard {shard_id} already exists in {self.shards_dir}")
        self.shards_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.shards_dir / tmp_name(shard_id)
        self.jpeg_quality = jpeg_quality or schema.config.jpeg_quality
        self.png_compression = png_compression
        self.plans = plan_schema(schema)
        try:
            group = zarr.open_group(zarr.storage.LocalStore(self.path), mode="w-")
            with _extensions_ok():
                _gather(group._async_group.create_array(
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
            self._records: list[EpisodeRecord] = []
            self._open: EpisodeMeta | None = None
            self._ep_start = 0
            self._n = 0
            self._done = False
            self._write_attrs(complete=False)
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
        doc = _read_json(p)
        doc.setdefault("attributes", {})[ATTR_KEY] = meta
        _atomic_write(p, json.dumps(doc).encode())

    # ---------------------------------------------------------------- protocol
    @property
    def num_frames(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        return _dir_nbytes(self.final_path if self._done else self.path)

    @property
    def episodes(self) -> list[EpisodeRecord]:
        return list(self._records)

    def begin_episode(self, meta: EpisodeMeta) -> None:
        if self._open is not None:
            raise SchemaError(f"episode {self._open.episode_id!r} is still open; end or abort it first")
        if any(r.meta.episode_id == meta.episode_id for r in self._records):
            raise SchemaError(f"episode {meta.episode_id!r} is already in shard {self.shard_id}")
        self._open = meta
        self._ep_start = self._n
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
        rec = EpisodeRecord(self._open, outcome, self._ep_start, self._n - self._ep_start)
        self._records.append(rec)
        self._cat_committed = {k: len(v) for k, v in self._categories.items()}
        if self._ep_stats is not None:
            self._stats = self._ep_stats
        self._open = None
        self._ep_start = self._n
        self._write_attrs(complete=False)
        return rec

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
            doc = _read_json(path)
            doc["shape"] = [self._n] + list(p.frame_shape)
            _atomic_write(path, json.dumps(doc, indent=2).encode())
        self._write_attrs(complete=True)
        os.rename(self.path, self.final_path)
        self._done = True
        return ShardInfo(self.shard_id, FORMAT, self._n, self.nbytes, list(self._records))

    def abort(self) -> None:
        """Discard the whole temp shard."""
        if not self._done:
            shutil.rmtree(self.path, ignore_errors=True)
            self._done = True


class ZarrShardWriter:
    """The Zarr shard writer of a format version: 2 (default) or 1 (to extend a dataset written as v1)."""

    def __new__(cls, shards_dir, shard_id: str, schema: FrameSchema, *, format_version: int = SHARD_VERSION_V2,
                **options):
        if format_version == 1:
            return v1.ZarrShardWriter(shards_dir, shard_id, schema, **options)
        if format_version != SHARD_VERSION_V2:
            raise UnknownVersionError(f"zarr shard format version {format_version!r} is not known")
        return ZarrShardWriterV2(shards_dir, shard_id, schema, **options)


# ------------------------------------------------------------------------------------------ reader
class ZarrShardReaderV2:
    """Reads a committed v2 shard (or, for salvage, the complete episodes of a temp one)."""

    format = FORMAT

    def __init__(self, path, schema: FrameSchema | None = None, *, allow_incomplete: bool = False,
                 cache_bytes_per_field: int = CACHE_BYTES_PER_FIELD, meta: dict | None = None):
        p = Path(path)
        self.path = str(p)
        self.meta = meta if meta is not None else _group_meta(p)
        if self.meta.get("shard_version") != SHARD_VERSION_V2:
            raise UnknownVersionError(f"{p}: not a v2 shard")
        self.complete = bool(self.meta.get("complete"))
        if not self.complete and not allow_incomplete:
            raise CorruptShardError(f"{p}: shard was never committed (writer interrupted); run `drivekit repair`")
        try:
            stored = FrameSchema.from_dict(self.meta["schema"])
            check_field_list(self.meta["schema"], stored, str(p))
            self.plans = {n: ArrayPlan.from_dict(n, d) for n, d in self.meta["arrays"].items()}
            self.episodes = [EpisodeRecord.from_dict(d) for d in self.meta["episodes"]]
            self._num_frames = int(self.meta["num_frames"])
            self.categories = {k: list(v) for k, v in self.meta.get("categories", {}).items()}
        except (KeyError, TypeError, ValueError) as e:
            raise CorruptShardError(f"{p}: shard attributes damaged ({type(e).__name__}: {e})") from None
        if schema is not None and [f.to_dict() for f in schema] != [f.to_dict() for f in stored]:
            raise SchemaError(f"{p}: shard fields differ from the dataset schema")
        self.schema = stored
        self._arrays_of: dict[str, list[str]] = {}
        for n, pl in self.plans.items():
            self._arrays_of.setdefault(pl.field, []).append(n)
        missing = [f for f in stored.names if f not in self._arrays_of]
        if missing:
            raise CorruptShardError(f"{p}: no arrays for fields {', '.join(missing)}")
        self._index: dict[tuple[str, int], np.ndarray] = {}
        self._entries: dict[tuple[str, int], list] = {}  # the index as Python ints, for one-row reads
        self._cache: dict[str, OrderedDict] = {}
        self._cached_bytes: dict[str, int] = {}
        self._cache_bytes = cache_bytes_per_field

    @property
    def num_frames(self) -> int:
        return self._num_frames

    @property
    def block_rows(self) -> int:
        return int(self.meta.get("block_rows", V2_BLOCK_ROWS))

    @property
    def stats(self) -> dict | None:
        return self.meta.get("stats")

    def chunk_rows(self, name: str) -> int:
        """Frames per inner chunk (the unit a read decodes): one."""
        return 1

    def array(self, name: str) -> zarr.Array:
        """The zarr-python array of a field (read-only; for images: the slots, see `<field>.length`)."""
        if name not in self.plans:
            raise SchemaError(f"shard has no array {name!r}")
        try:
            if getattr(self, "_group", None) is None:
                self._group = zarr.open_group(zarr.storage.LocalStore(self.path, read_only=True), mode="r")
            return self._group[name]
        except Exception as e:
            raise CorruptShardError(f"{self.path}: array {name!r} unreadable ({type(e).__name__}: {e})") from None

    def field_nbytes(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for n, pl in self.plans.items():
            out[pl.field] = out.get(pl.field, 0) + _dir_nbytes(Path(self.path) / n)
        return out

    # ---------------------------------------------------------------- inner chunks
    def _outer_index(self, name: str, outer: int) -> np.ndarray:
        key = (name, outer)
        idx = self._index.get(key)
        if idx is None:
            plan = self.plans[name]
            path = Path(self.path) / name / chunk_key(plan, outer)
            n_inner = plan.outer_rows
            with open(path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                tail = 16 * n_inner + 4
                if size < tail:
                    raise ValueError("outer chunk file truncated")
                idx = parse_index(os.pread(f.fileno(), tail, size - tail), n_inner, size)
            self._index[key] = idx
        return idx

    def _close_files(self, name: str | None = None) -> None:
        _OPEN_FILES.close(self.path, name)

    def _read_rows(self, name: str, rows) -> list[np.ndarray]:
        """Decoded values of one array at `rows` (sorted unique), each raising CorruptShardError on damage.

        The per-row cost is what a uniform random read pays for every array of a sample, so this works on
        Python ints and kept file descriptors (no Path objects, no numpy bookkeeping per row)."""
        plan = self.plans[name]
        R = plan.outer_rows
        rows = [int(r) for r in rows]
        out = []
        k = 0
        while k < len(rows):
            o = rows[k] // R
            j = k
            while j < len(rows) and rows[j] // R == o:
                j += 1
            sel = rows[k:j]
            key = (self.path, name, o)
            try:
                ent = self._entries.get((name, o))
                if ent is None:
                    ent = self._entries[(name, o)] = self._outer_index(name, o).tolist()
                ent = [ent[r - o * R] for r in sel]
                for r, (off, _) in zip(sel, ent):
                    if off == EMPTY:
                        raise CorruptShardError(f"{self.path}: field {plan.field!r} frame {r} missing "
                                                f"(array {name!r}: inner chunk not stored)")
                fd = _OPEN_FILES.acquire(key, os.path.join(self.path, name, chunk_key(plan, o)))
                try:
                    blobs = [os.pread(fd, ent[0][1], ent[0][0])] if len(sel) == 1 else _read_ranges(fd, ent)
                finally:
                    _OPEN_FILES.release(key)
            except (OSError, ValueError) as e:
                raise CorruptShardError(f"{self.path}: field {plan.field!r} frames {sel[0]}-{sel[-1]} "
                                        f"unreadable (array {name!r}, outer chunk {o}: {_why(e)})") from None
            for r, data in zip(sel, blobs):
                try:
                    out.append(decode_inner(plan, data))
                except Exception as e:
                    raise CorruptShardError(f"{self.path}: field {plan.field!r} frame {r} unreadable "
                                            f"(array {name!r}: {_why(e)})") from None
            k = j
        return out

    def _load(self, names, rows) -> None:
        """Decode the inner chunks of `rows` of every array of `names` not yet cached."""
        rows = sorted({int(r) for r in rows})
        for field in names:
            for a in self._arrays_of[field]:
                cache = self._cache.get(a)
                if cache is None:
                    cache = self._cache[a] = OrderedDict()
                need = [r for r in rows if r not in cache]
                if need:
                    added = 0
                    for r, v in zip(need, self._read_rows(a, need)):
                        cache[r] = v
                        added += v.nbytes
                    self._cached_bytes[a] = self._cached_bytes.get(a, 0) + added

    def _rows(self, rows) -> np.ndarray:
        if rows is None:
            return np.arange(self._num_frames)
        if isinstance(rows, slice):
            return np.arange(self._num_frames)[rows]
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self._num_frames):
            raise IndexError(f"rows out of range for shard with {self._num_frames} frames")
        return rows

    def chunk_tasks(self, names, rows) -> list:
        """One callable that decodes what `rows` need (Dataset.read_fields runs them across shards)."""
        rows = self._rows(rows)
        names = list(names)
        rows = rows.tolist()
        if all(r in self._cache.get(a, ()) for f in names for a in self._arrays_of[f] for r in rows):
            return []
        return [functools.partial(self._load, names, rows)]

    def _evict(self, name: str) -> None:
        cache = self._cache.get(name)
        if not cache:
            return
        total = self._cached_bytes.get(name, 0)  # kept up to date by _load: no walk over the cache per read
        while len(cache) > 1 and total > self._cache_bytes:
            _, old = cache.popitem(last=False)
            total -= old.nbytes
        self._cached_bytes[name] = total

    def read_fields(self, names, rows=None, *, encoded: bool = False, out: dict | None = None,
                    out_pos: np.ndarray | None = None) -> dict:
        """Values of several fields for `rows` (see ZarrShardReader v1: same contract)."""
        names = list(names)
        for n in names:
            if n not in self.schema:
                raise SchemaError(f"shard has no field {n!r}")
        rows = self._rows(rows)
        self._load(names, rows)
        if out is None:
            out = {n: alloc_output(self.schema[n], len(rows), encoded) for n in names}
            out_pos = np.arange(len(rows))
        for name in names:
            spec = self.schema[name]
            arrays = self._arrays_of[name]
            caches = [self._cache[a] for a in arrays]
            dst = out[name]
            if spec.codec in IMAGE_CODECS:
                for p, r in zip(out_pos, rows):
                    slot, n = caches[0][int(r)], int(caches[1][int(r)])
                    if not 0 <= n <= slot.size:
                        raise CorruptShardError(f"{self.path}: field {name!r} frame {int(r)}: image length {n} "
                                                f"outside its {slot.size}-byte slot")
                    data = slot[:n].tobytes()
                    if encoded:
                        dst[p] = EncodedImage(data, spec.codec)
                        continue
                    try:
                        decode_image(data, spec.shape, out=dst[p])
                    except CorruptShardError as e:
                        raise CorruptShardError(f"{self.path}: field {name!r}: {e}") from None
            elif spec.dtype == "str":
                cats = self.categories.get(name, [])
                for p, r in zip(out_pos, rows):
                    c = int(caches[0][int(r)])
                    if not 0 <= c < len(cats):
                        raise CorruptShardError(f"{self.path}: field {name!r} frame {int(r)}: code {c} has no "
                                                "category")
                    dst[p] = cats[c]
            elif len(rows) == 1 or math.prod(spec.shape) * dst.itemsize >= BIG_FRAME_BYTES:
                # one frame, or big frames: each straight from the cache into its place (stacking first
                # would copy every big frame twice)
                cache = caches[0]
                for p, r in zip(out_pos, rows):
                    copy_into(dst, slice(int(p), int(p) + 1), cache[int(r)][None])
            else:
                cache = caches[0]
                vals = np.stack([cache[int(r)] for r in rows]) if len(rows) else np.zeros((0,) + spec.shape)
                pos = out_pos
                if len(pos) and consecutive(np.asarray(pos)):
                    pos = slice(int(pos[0]), int(pos[-1]) + 1)
                copy_into(dst, pos, vals)
            for a in arrays:
                self._evict(a)
        return out

    def read_field(self, name: str, rows=None, *, encoded: bool = False):
        return self.read_fields([name], rows, encoded=encoded)[name]

    def read_encoded(self, name: str, rows=None) -> list[EncodedImage]:
        return self.read_field(name, rows, encoded=True)

    def read_frame(self, row: int, *, encoded: bool = False) -> dict:
        vals = self.read_fields(self.schema.names, [row], encoded=encoded)
        return {k: v[0] for k, v in vals.items()}

    def iter_frames(self, *, encoded: bool = False, block: int | None = None):
        block = block or 64
        names = self.schema.names
        for start in range(0, self._num_frames, block):
            rows = np.arange(start, min(start + block, self._num_frames))
            vals = self.read_fields(names, rows, encoded=encoded)
            for i in range(len(rows)):
                yield {k: v[i] for k, v in vals.items()}

    # ---------------------------------------------------------------- checks
    def damaged_rows(self) -> tuple[dict[int, str], list[str]]:
        """({row: why} for every frame with an inner chunk that is missing or does not decode, other problems).

        Every inner chunk of every row < num_frames is read and checked (crc32c, decode, image length)."""
        n = self._num_frames
        bad: dict[int, str] = {}
        other: list[str] = []
        for name, plan in self.plans.items():
            adir = Path(self.path) / name
            if not (adir / "zarr.json").is_file():
                other.append(f"array {name!r} has no zarr.json")
                for r in range(n):
                    bad.setdefault(r, f"array {name!r} missing")
                continue
            if self.complete:
                try:
                    shape = _read_json(adir / "zarr.json").get("shape")
                except ValueError:
                    shape = None
                if shape != [n] + list(plan.frame_shape):
                    other.append(f"field {plan.field!r}: array {name!r} has shape {shape}, expected "
                                 f"{[n] + list(plan.frame_shape)}")
            R = plan.outer_rows
            for o in range(-(-n // R)):
                rows = np.arange(o * R, min((o + 1) * R, n))
                try:
                    vals = self._read_rows(name, rows)
                except CorruptShardError:  # find exactly which rows
                    for r in rows:
                        try:
                            self._read_rows(name, np.array([r]))
                        except CorruptShardError as e:
                            bad.setdefault(int(r), str(e).split(": ", 1)[-1])
                    continue
                if plan.role == "length":
                    slot = self.plans[plan.field].frame_shape[0]
                    for r, v in zip(rows, vals):
                        if not 0 <= int(v) <= slot:
                            bad.setdefault(int(r), f"field {plan.field!r} frame {int(r)}: image length out of range")
                if plan.role == "code":
                    cats = len(self.categories.get(plan.field, []))
                    for r, v in zip(rows, vals):
                        if not 0 <= int(v) < cats:
                            bad.setdefault(int(r), f"field {plan.field!r} frame {int(r)}: code without a category")
            for k in [k for k in self._index if k[0] == name]:
                del self._index[k]
                self._entries.pop(k, None)
            self._close_files(name)
        return bad, other

    def holds_unfinished_frames(self) -> bool:
        """Whether any array stores inner chunks past the last complete episode (a writer killed mid-episode)."""
        n = self._num_frames
        for name, plan in self.plans.items():
            R = plan.outer_rows
            cdir = Path(self.path) / name / "c"
            outers = sorted(int(c) for c in os.listdir(cdir) if c.isdigit()) if cdir.is_dir() else []
            for o in outers:
                if (o + 1) * R <= n:
                    continue
                try:
                    idx = self._outer_index(name, o)
                except (OSError, ValueError):
                    return True
                first = max(0, n - o * R)
                if np.any(idx[first:, 0] != EMPTY):
                    return True
        return False

    def verify(self) -> list[str]:
        """Every inner chunk of every field (crc32c, decode), shapes, and episode records against attrs."""
        problems = []
        name = Path(self.path).name
        n = self._num_frames
        expect = 0
        for rec in self.episodes:
            if rec.start_row != expect:
                problems.append(f"{name}: episode {rec.meta.episode_id} starts at row {rec.start_row}, "
                                f"expected {expect}")
            expect = rec.start_row + rec.num_frames
        if expect != n:
            problems.append(f"{name}: episodes cover {expect} rows but the shard records {n} frames")
        bad, other = self.damaged_rows()
        problems += [f"{name}: {p}" for p in other]
        if bad:
            rows = sorted(bad)
            eps = sorted({r.meta.episode_id for r in self.episodes for b in rows
                          if r.start_row <= b < r.start_row + r.num_frames})
            problems.append(f"{name}: {len(rows)} damaged frame(s) (rows {_ranges(rows)}; episodes "
                            f"{', '.join(eps) or '-'}): {bad[rows[0]]}")
        if not bad and "episode_id" in self.schema:
            try:
                ids = self.read_field("episode_id")
                for rec in self.episodes:
                    got = set(ids[rec.start_row:rec.start_row + rec.num_frames])
                    if got and got != {rec.meta.episode_id}:
                        problems.append(f"{name}: rows of episode {rec.meta.episode_id} hold episode ids {sorted(got)}")
            except CorruptShardError as e:
                problems.append(f"{name}: {str(e).split(': ', 1)[-1]}")
        self._cache.clear()
        self._cached_bytes.clear()
        return problems

    def close(self) -> None:
        self._cache.clear()
        self._cached_bytes.clear()
        self._index.clear()
        self._entries.clear()
        self._close_files()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _read_ranges(fd: int, ent) -> list[bytes]:
    """The bytes of each (offset, nbytes) entry, in order: one pread per run of back-to-back entries (rows
    read in order), never the bytes between entries that are not asked for."""
    out: list[bytes] = []
    k = 0
    while k < len(ent):
        j = k + 1
        while j < len(ent) and int(ent[j][0]) == int(ent[j - 1][0]) + int(ent[j - 1][1]):
            j += 1
        lo, hi = int(ent[k][0]), int(ent[j - 1][0]) + int(ent[j - 1][1])
        blob = os.pread(fd, hi - lo, lo)
        out += [blob[int(off) - lo:int(off) - lo + int(nb)] for off, nb in ent[k:j]]
        k = j
    return out


class _OpenFiles:
    """Descriptors of recently read outer chunk files, shared by every reader of the process and capped, so
    a uniform random read opens no file it read lately and a dataset of many shards cannot exhaust the
    process's descriptors. The chunk loads of several shards run on threads (run_tasks): a descriptor in use
    is never closed, so a pread never lands on a number the kernel has since given to another file."""

    def __init__(self, limit: int):
        self.limit = limit
        self.fds: OrderedDict[tuple[str, str, int], list[int]] = OrderedDict()  # key -> [fd, users]
        self.lock = threading.Lock()

    def acquire(self, key: tuple[str, str, int], path: str) -> int:
        with self.lock:
            e = self.fds.get(key)
            if e is not None:
                self.fds.move_to_end(key)
                e[1] += 1
                return e[0]
        fd = os.open(path, os.O_RDONLY)
        with self.lock:
            e = self.fds.get(key)
            if e is not None:  # another thread opened it meanwhile
                os.close(fd)
                e[1] += 1
                return e[0]
            self.fds[key] = [fd, 1]
            self._trim()
        return fd

    def release(self, key: tuple[str, str, int]) -> None:
        with self.lock:
            e = self.fds.get(key)
            if e is not None:
                e[1] -= 1
            self._trim()

    def _trim(self) -> None:
        if len(self.fds) <= self.limit:
            return
        for k in [k for k, e in self.fds.items() if e[1] == 0][:len(self.fds) - self.limit]:  # oldest first
            os.close(self.fds.pop(k)[0])

    def close(self, shard: str, name: str | None = None) -> None:
        """Close the idle descriptors of a shard (of one array): the reader is closing or done with them."""
        with self.lock:
            for k in [k for k, e in self.fds.items() if k[0] == shard and (name is None or k[1] == name) and not e[1]]:
                os.close(self.fds.pop(k)[0])

    def after_fork(self) -> None:
        """In a forked child (a DataLoader worker): no thread of the parent holds the lock or a descriptor."""
        self.lock = threading.Lock()
        for e in self.fds.values():
            e[1] = 0


_OPEN_FILES = _OpenFiles(MAX_OPEN_FILES)
os.register_at_fork(after_in_child=_OPEN_FILES.after_fork)


def _why(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}" if not isinstance(e, FileNotFoundError) else "file missing"


def _ranges(rows: list[int]) -> str:
    out, start, prev = [], rows[0], rows[0]
    for r in rows[1:] + [None]:
        if r is not None and r == prev + 1:
            prev = r
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if r is not None:
            start = prev = r
    return ", ".join(out[:8]) + (" ..." if len(out) > 8 else "")


def _group_meta(p: Path) -> dict:
    if not p.is_dir() or not (p / "zarr.json").is_file():
        raise CorruptShardError(f"{p}: not a zarr shard (no zarr.json)")
    try:
        doc = _read_json(p / "zarr.json")
        meta = doc.get("attributes", {}).get(ATTR_KEY)
    except Exception as e:  # a damaged zarr.json
        raise CorruptShardError(f"{p}: cannot open zarr group ({type(e).__name__}: {e})") from None
    if not isinstance(meta, dict) or "shard_version" not in meta:
        raise CorruptShardError(f"{p}: not a drivekit shard (no '{ATTR_KEY}' attributes)")
    if meta["shard_version"] not in READABLE_SHARD_VERSIONS:
        raise UnknownVersionError(f"{p}: shard version {meta['shard_version']!r} is not known "
                                  f"(this drivekit reads versions {', '.join(map(str, READABLE_SHARD_VERSIONS))}); "
                                  "upgrade drivekit")
    return meta


def ZarrShardReader(path, schema: FrameSchema | None = None, *, allow_incomplete: bool = False, **kw):
    """The reader for a shard of either version (v1: zarr_shard_v1.ZarrShardReader)."""
    meta = _group_meta(Path(path))
    if meta["shard_version"] == 1:
        return v1.ZarrShardReader(path, schema, allow_incomplete=allow_incomplete, **kw)
    return ZarrShardReaderV2(path, schema, allow_incomplete=allow_incomplete, meta=meta, **kw)


def open_zarr_shard(path, schema: FrameSchema | None = None):
    return ZarrShardReader(path, schema)


def shard_version_of(path) -> int:
    return int(_group_meta(Path(path))["shard_version"])


def salvage_zarr_shard(path, shards_dir, new_shard_id: str, schema: FrameSchema | None = None) -> ShardInfo | None:
    """Write every readable frame of a damaged or temp shard into a fresh committed shard (same version).

    v2 salvages at the granularity of the damage: an episode whose frames all read is copied whole; one with
    damaged frames is copied as its runs of intact frames. The first run keeps the episode id and, when it
    reaches the episode's end, its outcome; a run that does not end the episode is recorded with outcome
    "running" (its end is not known), a run that does not start it gets the id `<id>@<first frame>`.
    Nothing is filled in: a lost frame is absent, never zeros."""
    try:
        version = shard_version_of(path)
    except (CorruptShardError, UnknownVersionError):
        return None
    if version == 1:
        return v1.salvage_zarr_shard(path, shards_dir, new_shard_id, schema)
    try:
        reader = ZarrShardReaderV2(path, allow_incomplete=True)
    except (CorruptShardError, SchemaError, UnknownVersionError):
        return None
    if schema is not None and [f.to_dict() for f in schema] != [f.to_dict() for f in reader.schema]:
        raise SchemaError(f"{path}: shard fields differ from the dataset schema")
    bad, _ = reader.damaged_rows()
    writer = ZarrShardWriterV2(shards_dir, new_shard_id, reader.schema)
    try:
        for rec in reader.episodes:
            for sub in _intact_runs(rec, bad):
                try:
                    _copy_run(reader, rec, sub, writer)
                except CorruptShardError:
                    continue
        if not writer.episodes:
            writer.abort()
            return None
        return writer.commit()
    except BaseException:
        writer.abort()
        raise


def _intact_runs(rec: EpisodeRecord, bad: dict[int, str]) -> list[tuple[int, int]]:
    """(first, stop) frame ranges of an episode whose rows are all intact."""
    runs, start = [], None
    for k in range(rec.num_frames + 1):
        ok = k < rec.num_frames and (rec.start_row + k) not in bad
        if ok and start is None:
            start = k
        elif not ok and start is not None:
            runs.append((start, k))
            start = None
    return runs


def _copy_run(reader, rec: EpisodeRecord, run: tuple[int, int], writer) -> None:
    a, b = run
    if (a, b) == (0, rec.num_frames):
        copy_episode(reader, rec, writer, reader.schema)
        return
    from dataclasses import replace
    eid = rec.meta.episode_id if a == 0 else f"{rec.meta.episode_id}@{a}"
    extras = {**rec.outcome.extras, "salvaged_from": rec.meta.episode_id, "frames": [a, b]}
    outcome = replace(rec.outcome, extras=extras) if b == rec.num_frames else \
        EpisodeOutcome("running", rec.outcome.route_completion, rec.outcome.num_steps, extras=extras)
    sub = EpisodeRecord(replace(rec.meta, episode_id=eid), outcome, rec.start_row + a, b - a)

    def rename(cols: dict) -> dict:
        if "episode_id" in cols:
            cols["episode_id"] = [eid] * len(cols["episode_id"])
        return cols

    copy_episode(reader, sub, writer, reader.schema, transform=rename)
