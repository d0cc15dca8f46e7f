"""Zarr v3 shards: one group per shard, one array per field with a leading frame axis.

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
leaves a temp shard whose complete episodes `salvage_zarr_shard` can recover. The reader decodes whole
chunks with the arrays' own zarr codecs, called synchronously, and keeps the last ones per field.
"""
from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import os
import shutil
import warnings
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
import zarr
from zarr.codecs import BytesCodec, Crc32cCodec, VLenBytesCodec, VLenUTF8Codec, ZstdCodec
from zarr.core.sync import sync

from schemas import (SHARD_VERSION, CorruptShardError, FieldSpec, FrameSchema, FrameValueError, SchemaError,
                     UnknownVersionError)

from .base import IMAGE_CODECS, EncodedImage, EpisodeMeta, EpisodeOutcome, EpisodeRecord, ShardInfo
from .formats import tmp_name
from .transfer import copy_episode
from .values import BLOCK_ROWS, alloc_output, check_field_list, consecutive, copy_into, run_tasks

FORMAT = "zarr"
ATTR_KEY = "drivekit"
CHUNK_BYTES = 2 << 20
MAX_CHUNK_ROWS = 1024
HEAVY_FRAME_BYTES = 4096  # fields with at least this much per frame chunk at most block_rows frames
CACHE_BYTES_PER_FIELD = 4 << 20


@contextlib.contextmanager
def _extensions_ok():
    """vlen-bytes and consolidated metadata are zarr-python extensions of v3 that zarr warns about on every
    use: any zarr v3 client reads the numeric arrays; the image byte arrays need zarr-python (or a client
    that knows its vlen-bytes codec), and a client without consolidated metadata reads each zarr.json."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*does not have a Zarr V3 specification.*")
        warnings.filterwarnings("ignore", message=r".*Consolidated metadata is currently not part.*")
        yield


def _gather(coros, return_exceptions: bool = False):
    """Run zarr coroutines concurrently in one trip to zarr's event loop (one sync call per batch).

    Every coroutine finishes before this returns, also when one fails: a write still in flight after an
    error (disk full) would otherwise recreate files in a temp shard that is being removed."""
    coros = list(coros)
    if not coros:
        return []

    async def run():
        return await asyncio.gather(*coros, return_exceptions=True)

    with _extensions_ok():  # zarr re-serialises metadata (and warns) on resize and attribute updates
        results = sync(run())
    if not return_exceptions:
        for r in results:
            if isinstance(r, BaseException):
                raise r
    return results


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


def encode_image(image: np.ndarray, codec: str, jpeg_quality: int = 90, png_compression: int = 3) -> bytes:
    bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    if codec == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)])
    if not ok:
        raise FrameValueError(f"could not encode image as {codec}")
    return buf.tobytes()


def decode_image(data: bytes, shape: tuple[int, ...], out: np.ndarray | None = None) -> np.ndarray:
    """RGB pixels of encoded image bytes (into `out` when given, saving a copy)."""
    if not data:  # an optional image never written
        if out is None:
            return np.zeros(shape, np.uint8)
        out[...] = 0
        return out
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape != tuple(shape):
        raise CorruptShardError(f"stored image does not decode to {tuple(shape)}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out)


def _dir_nbytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.stat(os.path.join(root, f)).st_size
            except FileNotFoundError:
                pass
    return total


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


class ZarrShardWriter:
    """Writes whole episodes into `shards_dir/.tmp-<uuid>-<shard_id>`; commit() renames it into place."""

    format = FORMAT

    def __init__(self, shards_dir, shard_id: str, schema: FrameSchema, *, chunk_bytes: int = CHUNK_BYTES,
                 block_rows: int = BLOCK_ROWS, jpeg_quality: int | None = None, png_compression: int = 3):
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
        self._chunk_bytes, self._block_rows = chunk_bytes, block_rows
        try:
            self._group = zarr.open_group(zarr.storage.LocalStore(self.path), mode="w-")
            specs = list(schema)
            with _extensions_ok():
                arrays = _gather(self._group._async_group.create_array(
                    spec.name, shape=(0,) + stored_shape(spec),
                    chunks=(chunk_rows(spec, chunk_bytes, block_rows),) + stored_shape(spec),
                    dtype=stored_dtype(spec), fill_value=fill_value(spec),
                    attributes={ATTR_KEY: self._field_attrs(spec)}, config={"write_empty_chunks": True},
                    **field_codecs(spec)) for spec in specs)
            self._cols = {spec.name: _Column(spec, zarr.Array(a)) for spec, a in zip(specs, arrays)}
            self._records: list[EpisodeRecord] = []
            self._open: EpisodeMeta | None = None
            self._ep_start = 0
            self._n = 0
            self._done = False
            self._write_attrs(complete=False)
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
        with _extensions_ok():
            self._group.update_attributes({ATTR_KEY: {
                "shard_version": SHARD_VERSION, "format": FORMAT, "complete": complete, "num_frames": self._ep_start,
                "schema": self.schema.to_dict(), "episodes": [r.to_dict() for r in self._records],
                "chunk_bytes": self._chunk_bytes, "block_rows": self._block_rows}})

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
        _gather(col.flush() for col in full)

    def end_episode(self, outcome: EpisodeOutcome) -> EpisodeRecord:
        if self._open is None:
            raise SchemaError("end_episode called with no open episode")
        _gather(col.flush() for col in self._cols.values() if col.flushed < len(col.buf))
        rec = EpisodeRecord(self._open, outcome, self._ep_start, self._n - self._ep_start)
        self._records.append(rec)
        self._open = None
        self._ep_start = self._n
        self._write_attrs(complete=False)
        return rec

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
        for col, data in zip(reload, _gather(c.array._async_array.getitem(slice(c.buf_start, start)) for c in reload)):
            col.buf = list(data) if start > col.buf_start else []
            col.flushed = len(col.buf)
        self._n = start
        self._open = None

    def commit(self) -> ShardInfo:
        if self._open is not None:
            raise SchemaError(f"episode {self._open.episode_id!r} is still open; end or abort it before commit")
        _gather(col.flush() for col in self._cols.values() if col.flushed < len(col.buf))
        _gather(col.array._async_array.resize((self._n,) + stored_shape(col.spec)) for col in self._cols.values())
        self._write_attrs(complete=True)
        with _extensions_ok():
            zarr.consolidate_metadata(self._group.store)
        os.rename(self.path, self.final_path)
        self._done = True
        return ShardInfo(self.shard_id, FORMAT, self._n, self.nbytes, list(self._records))

    def abort(self) -> None:
        """Discard the whole temp shard."""
        if not self._done:
            shutil.rmtree(self.path, ignore_errors=True)
            self._done = True


# ------------------------------------------------------------------------------------------ reader
class _ChunkDecoder:
    """One field's chunks, decoded without zarr's event loop: read the chunk file, then run the array's
    codec chain backwards with each zarr codec's synchronous decode. Falls back to zarr's own (async)
    read if this zarr version does not offer that."""

    def __init__(self, array: zarr.Array):
        self.array = array
        aa = array._async_array
        self.md = aa.metadata
        self.ndim = len(array.shape)
        self.chunk_shape = array.chunks
        try:
            from zarr.abc.codec import ArrayBytesCodec, BytesBytesCodec
            from zarr.core.buffer import default_buffer_prototype
            self.prototype = default_buffer_prototype()
            self.spec = self.md.get_chunk_spec((0,) * self.ndim, aa.config, self.prototype)
            codecs = list(self.md.codecs)
            self.array_bytes = next(c for c in codecs if isinstance(c, ArrayBytesCodec))
            self.bytes_bytes = [c for c in codecs if isinstance(c, BytesBytesCodec)][::-1]
            self.sync = all(hasattr(c, "_decode_sync") for c in [self.array_bytes, *self.bytes_bytes]) and \
                len(codecs) == 1 + len(self.bytes_bytes) and isinstance(aa.store_path.store, zarr.storage.LocalStore)
            self.dir = Path(aa.store_path.store.root) / aa.store_path.path if self.sync else None
        except Exception:  # an API this code does not know: use zarr's public path
            self.sync = False

    def decode(self, c: int) -> np.ndarray:
        """Chunk c, decoded. Only chunks under a shard's recorded rows are ever asked for, and the writer
        writes every one of those (write_empty_chunks, and end_episode flushes before recording the
        episode): a missing chunk file is damage, never the fill value zarr would make up for it."""
        key = self.md.encode_chunk_key((c,) + (0,) * (self.ndim - 1))
        if not self.sync:
            if not _gather([self.array._async_array.store_path.store.exists(
                    f"{self.array._async_array.store_path.path}/{key}".lstrip("/"))])[0]:
                raise CorruptShardError(f"field {self.array.basename!r} chunk {c} is missing")
            r = self.chunk_shape[0]
            return self.array[c * r:(c + 1) * r]
        try:
            raw = (self.dir / key).read_bytes()
        except FileNotFoundError:
            raise CorruptShardError(f"field {self.array.basename!r} chunk {c} is missing") from None
        buf = self.prototype.buffer.from_bytes(raw)
        for codec in self.bytes_bytes:
            buf = codec._decode_sync(buf, self.spec)
        return self.array_bytes._decode_sync(buf, self.spec).as_numpy_array()


class ZarrShardReader:
    """Reads a committed shard (or, for salvage, the complete episodes of a temp one).

    Whole chunks are read and decoded, and the last ones kept per field (about 4 MB of decoded data per
    field, never less than one chunk), so reading rows in order or chunk by chunk costs one decode each.
    """

    format = FORMAT

    def __init__(self, path, schema: FrameSchema | None = None, *, allow_incomplete: bool = False,
                 cache_bytes_per_field: int = CACHE_BYTES_PER_FIELD):
        p = Path(path)
        self.path = str(p)
        if not p.is_dir() or not (p / "zarr.json").is_file():
            raise CorruptShardError(f"{p}: not a zarr shard (no zarr.json)")
        try:
            with _extensions_ok():
                self._group = zarr.open_group(zarr.storage.LocalStore(p, read_only=True), mode="r")
            meta = self._group.attrs.get(ATTR_KEY)
        except Exception as e:  # zarr raises many kinds for a damaged zarr.json
            raise CorruptShardError(f"{p}: cannot open zarr group ({type(e).__name__}: {e})") from None
        if not isinstance(meta, dict) or "shard_version" not in meta:
            raise CorruptShardError(f"{p}: not a drivekit shard (no '{ATTR_KEY}' attributes)")
        if meta["shard_version"] != SHARD_VERSION:
            raise UnknownVersionError(f"{p}: shard version {meta['shard_version']!r} is not known "
                                      f"(this drivekit reads version {SHARD_VERSION}); upgrade drivekit")
        self.complete = bool(meta.get("complete"))
        if not self.complete and not allow_incomplete:
            raise CorruptShardError(f"{p}: shard was never committed (writer interrupted); run `drivekit repair`")
        stored = FrameSchema.from_dict(meta["schema"])
        check_field_list(meta["schema"], stored, str(p))
        if schema is not None and [f.to_dict() for f in schema] != [f.to_dict() for f in stored]:
            raise SchemaError(f"{p}: shard fields differ from the dataset schema")
        self.schema = stored
        self.episodes = [EpisodeRecord.from_dict(d) for d in meta["episodes"]]
        self._num_frames = int(meta["num_frames"])
        self.meta = meta
        self._arrays: dict[str, zarr.Array] = {}
        self._cache: dict[str, OrderedDict] = {}
        self._cache_bytes = cache_bytes_per_field
        self._decoders: dict[str, _ChunkDecoder] = {}

    @property
    def num_frames(self) -> int:
        return self._num_frames

    def array(self, name: str) -> zarr.Array:
        if name not in self._arrays:
            if name not in self.schema:
                raise SchemaError(f"shard has no field {name!r}")
            try:
                with _extensions_ok():
                    self._arrays[name] = self._group[name]
            except Exception as e:
                raise CorruptShardError(f"{self.path}: field {name!r} unreadable ({type(e).__name__}: {e})") from None
        return self._arrays[name]

    def chunk_rows(self, name: str) -> int:
        return self.array(name).chunks[0]

    def field_nbytes(self) -> dict[str, int]:
        """Stored bytes per field (its chunk files)."""
        return {spec.name: _dir_nbytes(Path(self.path) / spec.name) for spec in self.schema}

    @property
    def block_rows(self) -> int:
        """Frames per chunk of the big fields: read this many consecutive rows and every chunk is used whole."""
        return int(self.meta.get("block_rows", BLOCK_ROWS))

    @property
    def stats(self) -> dict | None:
        """None: a v1 shard stores no statistics (finalize computes them in a streaming pass)."""
        return None

    # ---------------------------------------------------------------- chunked reads
    def _rows(self, rows) -> np.ndarray:
        if rows is None:
            return np.arange(self._num_frames)
        if isinstance(rows, slice):
            return np.arange(self._num_frames)[rows]
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self._num_frames):
            raise IndexError(f"rows out of range for shard with {self._num_frames} frames")
        return rows

    def _chunk_slice(self, name: str, c: int) -> slice:
        r = self.chunk_rows(name)
        return slice(c * r, min((c + 1) * r, self._num_frames))

    def missing_chunks(self, names, rows) -> list[tuple[str, int]]:
        rows = self._rows(rows)
        out = []
        for name in names:
            cache = self._cache.get(name, {})
            out += [(name, int(c)) for c in np.unique(rows // self.chunk_rows(name)) if int(c) not in cache]
        return out

    def _load(self, name: str, c: int) -> None:
        """Decode chunk c of a field into the cache: the chunk file read and the array's own zarr codecs
        run synchronously (zarr's async path costs about as much again as the decoding itself)."""
        try:
            decoder = self._decoders.get(name) or self._decoders.setdefault(name, _ChunkDecoder(self.array(name)))
            data = decoder.decode(c)[: self._chunk_slice(name, c).stop - c * self.chunk_rows(name)]
        except CorruptShardError as e:
            raise CorruptShardError(f"{self.path}: {e}") from None
        except Exception as e:  # crc32c mismatch, truncated chunk, codec error
            raise CorruptShardError(f"{self.path}: field {name!r} chunk {c} unreadable "
                                    f"({type(e).__name__}: {e})") from None
        self._cache.setdefault(name, OrderedDict())[c] = data

    def chunk_tasks(self, names, rows) -> list:
        """Callables that load the chunks `rows` need into the cache (run them together across shards)."""
        return [functools.partial(self._load, n, c) for n, c in self.missing_chunks(names, rows)]

    def _evict(self, name: str) -> None:
        cache = self._cache.get(name)
        if not cache:
            return
        size = lambda a: a.nbytes if a.dtype != object else 64 * a.size  # noqa: E731
        total = sum(size(a) for a in cache.values())
        while len(cache) > 1 and total > self._cache_bytes:
            _, old = cache.popitem(last=False)
            total -= size(old)

    def read_fields(self, names, rows=None, *, encoded: bool = False, out: dict | None = None,
                    out_pos: np.ndarray | None = None) -> dict:
        """Values of several fields for `rows`; one concurrent read for every chunk not already cached.

        encoded=True gives image fields as EncodedImage (the stored bytes) instead of decoding them.
        out/out_pos: fill preallocated outputs (see alloc_output) at positions out_pos instead of new ones,
        so a read across shards copies each value once.
        """
        names = list(names)
        rows = self._rows(rows)
        run_tasks(self.chunk_tasks(names, rows))
        if out is None:
            out = {n: alloc_output(self.schema[n], len(rows), encoded) for n in names}
            out_pos = np.arange(len(rows))
        for name in names:
            spec = self.schema[name]
            r = self.chunk_rows(name)
            cache = self._cache.get(name, {})
            chunk_ids = rows // r
            for c in np.unique(chunk_ids):
                chunk = cache[int(c)]
                cache.move_to_end(int(c))
                sel = np.flatnonzero(chunk_ids == c)
                src, pos = rows[sel] - c * r, out_pos[sel]
                if consecutive(src) and consecutive(pos):  # sorted reads: one copy, no gather
                    src, pos = slice(src[0], src[-1] + 1), slice(pos[0], pos[-1] + 1)
                self._place(spec, chunk[src], out[name], pos, encoded)
            self._evict(name)
        return out

    def _place(self, spec: FieldSpec, vals: np.ndarray, dst, pos: np.ndarray, encoded: bool) -> None:
        if isinstance(pos, slice):
            pos = range(pos.start, pos.stop) if spec.codec in IMAGE_CODECS or spec.dtype == "str" else pos
        if spec.codec in IMAGE_CODECS:
            for p, v in zip(pos, vals):
                if encoded:
                    dst[p] = EncodedImage(bytes(v), spec.codec)
                    continue
                try:
                    decode_image(bytes(v), spec.shape, out=dst[p])
                except CorruptShardError as e:
                    raise CorruptShardError(f"{self.path}: field {spec.name!r}: {e}") from None
        elif spec.dtype == "str":
            for p, v in zip(pos, vals):
                dst[p] = str(v)
        else:
            copy_into(dst, pos, vals)

    def read_field(self, name: str, rows=None, *, encoded: bool = False):
        return self.read_fields([name], rows, encoded=encoded)[name]

    def read_encoded(self, name: str, rows=None) -> list[EncodedImage]:
        return self.read_field(name, rows, encoded=True)

    def read_frame(self, row: int, *, encoded: bool = False) -> dict:
        vals = self.read_fields(self.schema.names, [row], encoded=encoded)
        return {k: v[0] for k, v in vals.items()}

    def iter_frames(self, *, encoded: bool = False, block: int | None = None):
        """Frames in row order, read block by block (one concurrent read per block)."""
        block = block or self.block_rows
        names = self.schema.names
        for start in range(0, self._num_frames, block):
            rows = np.arange(start, min(start + block, self._num_frames))
            vals = self.read_fields(names, rows, encoded=encoded)
            for i in range(len(rows)):
                yield {k: v[i] for k, v in vals.items()}

    # ---------------------------------------------------------------- checks
    def holds_unfinished_frames(self) -> bool:
        """Whether any field has data written after the last complete episode (a temp shard whose writer
        was killed mid-episode). Padding past the end is fill values; only chunks on disk are read."""
        n = self._num_frames
        for spec in self.schema:
            arr = self.array(spec.name)
            r = arr.chunks[0]
            chunk_dir = Path(self.path) / spec.name / "c"
            written = sorted(int(c) for c in os.listdir(chunk_dir) if c.isdigit()) if chunk_dir.is_dir() else []
            for c in (c for c in written if (c + 1) * r > n):
                tail = arr[max(n, c * r):min((c + 1) * r, arr.shape[0])]
                if tail.dtype == object:
                    if any(len(v) for v in tail.reshape(-1)):
                        return True
                elif np.any(tail):
                    return True
        return False

    def verify(self) -> list[str]:
        """Read every chunk of every field (crc32c) and check shapes and episode records against attrs."""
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
        for spec in self.schema:
            try:
                arr = self.array(spec.name)
            except CorruptShardError as e:
                problems.append(f"{name}: {e}")
                continue
            if arr.shape[1:] != stored_shape(spec) or (self.complete and arr.shape[0] != n) or arr.shape[0] < n:
                problems.append(f"{name}: field {spec.name!r} has shape {arr.shape}, "
                                f"expected {(n,) + stored_shape(spec)}")
                continue
            nchunks = -(-n // arr.chunks[0])
            if self.complete and arr.nchunks_initialized < nchunks:
                problems.append(f"{name}: field {spec.name!r} is missing {nchunks - arr.nchunks_initialized} "
                                f"of {nchunks} chunks")
            per_trip = max(1, (64 << 20) // max(1, arr.chunks[0] * frame_nbytes(spec)))
            for first in range(0, nchunks, per_trip):
                got = run_tasks([functools.partial(self._load, spec.name, c)
                                 for c in range(first, min(first + per_trip, nchunks))], return_exceptions=True)
                problems += [f"{name}: {str(e).split(': ', 1)[-1]}" for e in got if isinstance(e, Exception)]
                self._cache.pop(spec.name, None)
        if not any("episode_id" in p for p in problems) and "episode_id" in self.schema:
            try:
                ids = self.read_field("episode_id")
                for rec in self.episodes:
                    got = set(ids[rec.start_row:rec.start_row + rec.num_frames])
                    if got and got != {rec.meta.episode_id}:
                        problems.append(f"{name}: rows of episode {rec.meta.episode_id} hold episode ids {sorted(got)}")
            except CorruptShardError:
                pass
        return problems

    def close(self) -> None:
        self._cache.clear()
        self._arrays.clear()
        self._decoders.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_zarr_shard(path, schema: FrameSchema | None = None) -> ZarrShardReader:
    return ZarrShardReader(path, schema)


def salvage_zarr_shard(path, shards_dir, new_shard_id: str, schema: FrameSchema | None = None) -> ShardInfo | None:
    """Write every complete, readable episode of a damaged or temp shard into a fresh committed shard."""
    try:
        reader = ZarrShardReader(path, allow_incomplete=True)
    except (CorruptShardError, SchemaError):
        return None
    if schema is not None and [f.to_dict() for f in schema] != [f.to_dict() for f in reader.schema]:
        raise SchemaError(f"{path}: shard fields differ from the dataset schema")
    writer = ZarrShardWriter(shards_dir, new_shard_id, reader.schema)
    try:
        for rec in reader.episodes:
            try:
                copy_episode(reader, rec, writer, reader.schema)
            except CorruptShardError:
                continue  # this episode has a damaged chunk: it stays in the quarantined original
        if not writer.episodes:
            writer.abort()
            return None
        return writer.commit()
    except BaseException:
        writer.abort()
        raise
