"""Zarr shards, format version 2: the layout (core data types and the v3 sharding codec, one frame per
inner chunk), and the inner-chunk and shard-index bytes that v2_writer writes and v2_reader reads.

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
the inner chunks asked for (pread + zstd + crc32c), without zarr's event loop. Version-1 shards (v1_writer,
v1_reader) are read and written by their own classes; shard.py picks by the shard's recorded version.
"""
from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import crc32c as _crc
import numpy as np
import zstandard
from numcodecs import Zstd

from schemas import FieldSpec, FrameSchema, SchemaError

from ..base import IMAGE_CODECS

BIG_FRAME_BYTES = 4096  # fields with at least this much per frame get BIG_OUTER_ROWS frames per file
BIG_OUTER_ROWS = 64
SMALL_OUTER_ROWS = 256  # the shard index costs 16 bytes per row of a file, used or not
COMPRESS_FROM_BYTES = 256  # smaller frames are stored uncompressed (crc32c only)
V2_BLOCK_ROWS = 16  # what ChunkBatchSampler groups by: consecutive frames share outer chunk files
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
    _check_crc(data)
    b = data[:-4]
    if plan.level is not None:
        b = _zstd(plan.level).decode(b)
    a = np.frombuffer(b, dtype=plan.np_dtype)
    if a.size != math.prod(plan.frame_shape):
        raise ValueError(f"decodes to {a.size} values, expected {math.prod(plan.frame_shape)}")
    return a.reshape(plan.frame_shape)


def _check_crc(data) -> None:
    if len(data) < 4 or struct.unpack("<I", data[-4:])[0] != _crc.crc32c(data[:-4]):
        raise ValueError("crc32c mismatch")


def decode_inner_into(plan: ArrayPlan, data: bytes, out: np.ndarray) -> None:
    """decode_inner straight into `out`, a C-contiguous array of the plan's dtype and frame shape (a row of the
    caller's result): no buffer of its own, no copy after. The stored frame's decoded size is checked before
    anything is written (zstd records it in the frame header)."""
    _check_crc(data)
    b = memoryview(data)[:-4]
    if plan.level is None:
        if len(b) != plan.frame_nbytes:
            raise ValueError(f"holds {len(b)} bytes, expected {plan.frame_nbytes}")
        out.reshape(-1).view(np.uint8)[:] = np.frombuffer(b, np.uint8)
        return
    try:
        size = zstandard.frame_content_size(b)
    except zstandard.ZstdError as e:
        raise ValueError(f"not a zstd frame ({e})") from None
    if size != plan.frame_nbytes:
        raise ValueError(f"decodes to {size} bytes, expected {plan.frame_nbytes}")
    _zstd(plan.level).decode(b, out=out)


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


def atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def read_outer_chunks(path: Path, n_inner: int) -> list[bytes | None]:
    raw = path.read_bytes()
    tail = 16 * n_inner + 4
    index = parse_index(raw[-tail:], n_inner, len(raw))
    return [None if o == EMPTY else raw[int(o):int(o) + int(n)] for o, n in index]
