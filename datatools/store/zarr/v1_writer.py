"""Zarr shards, format version 1: the writer, kept so that a dataset written as v1 is extended as v1.

Per-field encoding (chosen by measurement, see bench/storage.py, which prints the alternatives):
  mask   uint8 masks        zstd level 3: on BEV masks it decodes ~4x faster than blosc bitshuffle+zstd for
                            ~75% of its ratio (both are >1000x smaller than the float32 .npy they replace)
  f16    float features     stored as float16, zstd level 1: the ratio of blosc shuffle+zstd-3 (or better)
                            at a quarter of its encoding time
  jpeg   images             cv2-encoded bytes in a variable-length bytes array, no second compression
  png    images             same, lossless
  raw    everything else    zstd level 1 (LiDAR: 7% larger than level 3, 10x faster to encode); strings
                            as vlen-utf8 + zstd
Every array ends its codec chain with crc32c, so a flipped bit in any chunk is caught on read.

Chunks hold several frames: about `chunk_bytes` of decoded data, at most `block_rows` frames for the big
fields (the random-read unit; see datatools.read.ChunkBatchSampler) and up to 1024 frames for small ones.
The writer buffers frames and writes whole chunks (each zarr call costs about a millisecond); at every
episode end it flushes what it holds and records the episode in the group attributes, so a killed writer
leaves a temp shard whose complete episodes `salvage_zarr_shard` can recover. v1_reader reads these shards.
"""
from __future__ import annotations

import math
import os
import shutil

import numpy as np
import zarr
from zarr.codecs import BytesCodec, Crc32cCodec, VLenBytesCodec, VLenUTF8Codec, ZstdCodec

from schemas import SHARD_VERSION, FieldSpec, FrameSchema, FrameValueError, SchemaError

from ..base import IMAGE_CODECS, EncodedImage, EpisodeMeta, EpisodeOutcome, EpisodeRecord, ShardInfo
from ..images import decode_image, encode_image
from ..values import BLOCK_ROWS
from .common import ATTR_KEY, FORMAT, WriterCommon, extensions_ok, gather

CHUNK_BYTES = 2 << 20
MAX_CHUNK_ROWS = 1024
HEAVY_FRAME_BYTES = 4096  # fields with at least this much per frame chunk at most block_rows frames


# ------------------------------------------------------------------------------------------ field plan
def stored_dtype(spec: FieldSpec):
    if spec.codec in IMAGE_CODECS:
        return zarr.dtype.VariableLengthBytes()
    if spec.dtype == "str":
        return str
    if spec.codec == "f16":
        return np.dtype("float16")
    return spec.np_dtype


def stored_shape(spec: FieldSpec) -> tuple[int, ...]:
    """Per-frame shape in the array: an encoded image is one bytes value per frame."""
    return () if spec.codec in IMAGE_CODECS else spec.shape


def fill_value(spec: FieldSpec):
    return b"" if spec.codec in IMAGE_CODECS else ("" if spec.dtype == "str" else 0)


def frame_nbytes(spec: FieldSpec) -> int:
    """Decoded bytes of one frame of a field (what a chunk's size is measured in)."""
    n = math.prod(spec.shape)
    if spec.dtype == "str":
        return 32
    return n * (2 if spec.codec == "f16" else np.dtype(spec.dtype).itemsize)


def chunk_rows(spec: FieldSpec, chunk_bytes: int = CHUNK_BYTES, block_rows: int = BLOCK_ROWS) -> int:
    b = max(frame_nbytes(spec), 1)
    rows = 2 ** round(math.log2(max(chunk_bytes / b, 1)))
    cap = block_rows if b >= HEAVY_FRAME_BYTES else MAX_CHUNK_ROWS
    return int(max(1, min(rows, cap)))


def field_codecs(spec: FieldSpec) -> dict:
    crc = Crc32cCodec()
    if spec.codec in IMAGE_CODECS:
        return {"serializer": VLenBytesCodec(), "compressors": [crc]}
    level = 3 if spec.codec == "mask" else 1
    serializer = VLenUTF8Codec() if spec.dtype == "str" else BytesCodec()
    return {"serializer": serializer, "compressors": [ZstdCodec(level=level), crc]}


# ------------------------------------------------------------------------------------------ writer
class _Column:
    """One field's array plus the frames of its current (not yet full) chunk."""

    def __init__(self, spec: FieldSpec, array: zarr.Array):
        self.spec = spec
        self.array = array
        self.rows = array.chunks[0]
        self.buf: list = []  # stored values of rows [buf_start, buf_start + len(buf))
        self.buf_start = 0  # a multiple of rows
        self.flushed = 0  # leading buf items already in the array
        self.capacity = array.shape[0]

    def padded_chunk(self):
        """The buffered rows padded with fill values to a whole chunk: zarr then writes the chunk without
        reading it back first (the padding past the last frame is cut off at commit)."""
        pad = self.rows - len(self.buf)
        if self.spec.codec in IMAGE_CODECS or self.spec.dtype == "str":
            out = np.empty(self.rows, dtype=object)
            out[:] = self.buf + [b"" if self.spec.codec in IMAGE_CODECS else ""] * pad
            return out
        out = np.stack(self.buf)
        if pad:
            out = np.concatenate([out, np.zeros((pad,) + out.shape[1:], out.dtype)])
        return out

    async def flush(self) -> None:
        """Write the buffered rows as one whole chunk."""
        stop = self.buf_start + self.rows
        if stop > self.capacity:
            new = max(stop, 2 * self.capacity)
            new = -(-new // self.rows) * self.rows
            await self.array._async_array.resize((new,) + stored_shape(self.spec))
            self.capacity = new
        await self.array._async_array.setitem(slice(self.buf_start, stop), self.padded_chunk())
        if len(self.buf) == self.rows:
            self.buf, self.buf_start, self.flushed = [], stop, 0
        else:
            self.flushed = len(self.buf)


class ZarrShardWriterV1(WriterCommon):
    """Writes whole episodes into `shards_dir/.tmp-<uuid>-<shard_id>`; commit() renames it into place."""

    def __init__(self, shards_dir, shard_id: str, schema: FrameSchema, *, chunk_bytes: int = CHUNK_BYTES,
                 block_rows: int = BLOCK_ROWS, jpeg_quality: int | None = None, png_compression: int = 3):
        self._place(shards_dir, shard_id, schema, jpeg_quality, png_compression)
        self._chunk_bytes, self._block_rows = chunk_bytes, block_rows
        try:
            self._group = zarr.open_group(zarr.storage.LocalStore(self.path), mode="w-")
            specs = list(schema)
            with extensions_ok():
                arrays = gather(self._group._async_group.create_array(
                    spec.name, shape=(0,) + stored_shape(spec),
                    chunks=(chunk_rows(spec, chunk_bytes, block_rows),) + stored_shape(spec),
                    dtype=stored_dtype(spec), fill_value=fill_value(spec),
                    attributes={ATTR_KEY: self._field_attrs(spec)}, config={"write_empty_chunks": True},
                    **field_codecs(spec)) for spec in specs)
            self._cols = {spec.name: _Column(spec, zarr.Array(a)) for spec, a in zip(specs, arrays)}
            self._start_empty()
        except BaseException:  # e.g. the disk filled up while creating the arrays
            shutil.rmtree(self.path, ignore_errors=True)
            raise

    def _field_attrs(self, spec: FieldSpec) -> dict:
        d = {"dtype": spec.dtype, "codec": spec.codec, "lossy_tol": spec.lossy_tol, "unit": spec.unit,
             "frame": spec.frame}
        if spec.codec == "jpeg":
            d["jpeg_quality"] = self.jpeg_quality
        return d

    def _write_attrs(self, complete: bool) -> None:
        with extensions_ok():
            self._group.update_attributes({ATTR_KEY: {
                "shard_version": SHARD_VERSION, "format": FORMAT, "complete": complete, "num_frames": self._ep_start,
                "schema": self.schema.to_dict(), "episodes": [r.to_dict() for r in self._records],
                "chunk_bytes": self._chunk_bytes, "block_rows": self._block_rows}})

    # ---------------------------------------------------------------- protocol
    def begin_episode(self, meta: EpisodeMeta) -> None:
        self._begin(meta)

    def _encode(self, spec: FieldSpec, value):
        if spec.codec in IMAGE_CODECS:
            if value is None:
                return b""
            if isinstance(value, EncodedImage):
                if value.codec == spec.codec:
                    return value.data
                value = decode_image(value.data, spec.shape)
            return encode_image(np.asarray(value, np.uint8), spec.codec, self.jpeg_quality, self.png_compression)
        if spec.dtype == "str":
            return "" if value is None else str(value)
        dtype = stored_dtype(spec)
        if value is None:
            return np.zeros(spec.shape, dtype)
        with np.errstate(over="ignore"):  # overflow is checked just below, with a clearer message
            out = np.array(value, dtype=dtype, copy=True)
        if spec.codec == "f16" and not np.isfinite(out).all() and np.isfinite(np.asarray(value)).all():
            raise FrameValueError(f"field {spec.name!r} exceeds the float16 range (|x| > 65504); "
                                  "store features with feature_codec='raw'")
        return out

    def write_frame(self, frame: dict) -> None:
        if self._open is None:
            raise SchemaError("write_frame called outside an episode (begin_episode first)")
        # encode every field before buffering any, so a bad value leaves the shard as it was
        values = [(col, self._encode(col.spec, frame.get(name))) for name, col in self._cols.items()]
        full = []
        for col, v in values:
            col.buf.append(v)
            if len(col.buf) == col.rows:
                full.append(col)
        self._n += 1
        gather(col.flush() for col in full)

    def end_episode(self, outcome: EpisodeOutcome) -> EpisodeRecord:
        if self._open is None:
            raise SchemaError("end_episode called with no open episode")
        gather(col.flush() for col in self._cols.values() if col.flushed < len(col.buf))
        return self._record_episode(outcome)

    def abort_episode(self) -> None:
        """Drop the open episode's frames; the shard is as it was after the last end_episode."""
        if self._open is None:
            return
        start = self._ep_start
        reload = []
        for col in self._cols.values():
            keep = start - col.buf_start
            if keep >= 0:
                del col.buf[keep:]
                col.flushed = min(col.flushed, keep)
            else:  # the chunk holding `start` was written out whole: read its leading rows back
                col.buf_start = start // col.rows * col.rows
                reload.append(col)
        for col, data in zip(reload, gather(c.array._async_array.getitem(slice(c.buf_start, start)) for c in reload)):
            col.buf = list(data) if start > col.buf_start else []
            col.flushed = len(col.buf)
        self._n = start
        self._open = None

    def commit(self) -> ShardInfo:
        if self._open is not None:
            raise SchemaError(f"episode {self._open.episode_id!r} is still open; end or abort it before commit")
        gather(col.flush() for col in self._cols.values() if col.flushed < len(col.buf))
        gather(col.array._async_array.resize((self._n,) + stored_shape(col.spec)) for col in self._cols.values())
        self._write_attrs(complete=True)
        with extensions_ok():
            zarr.consolidate_metadata(self._group.store)
        os.rename(self.path, self.final_path)
        self._done = True
        return ShardInfo(self.shard_id, FORMAT, self._n, self.nbytes, list(self._records))
