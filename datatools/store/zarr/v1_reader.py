"""Zarr shards, format version 1: the reader (and the salvage of a damaged or temp v1 shard).

The reader decodes whole chunks with the arrays' own zarr codecs, called synchronously, and keeps the last
ones per field. This is the one v1 reader: shard.ZarrShardReader hands it out for a shard whose
attributes say version 1, and `drivekit migrate` reads v1 datasets through it.
"""
from __future__ import annotations

import functools
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import zarr
from zarr.abc.codec import ArrayBytesCodec, BytesBytesCodec
from zarr.core.buffer import default_buffer_prototype

from schemas import SHARD_VERSION, CorruptShardError, FieldSpec, FrameSchema, SchemaError, UnknownVersionError

from ..base import IMAGE_CODECS, EncodedImage, EpisodeRecord, ShardInfo
from ..images import decode_image
from ..transfer import copy_episode
from ..values import BLOCK_ROWS, alloc_output, check_field_list, consecutive, copy_into, run_tasks
from .common import (ATTR_KEY, CACHE_BYTES_PER_FIELD, ReaderCommon, commit_salvaged, dir_nbytes, extensions_ok,
                     gather)
from .v1_writer import ZarrShardWriterV1, frame_nbytes, stored_shape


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
            if not gather([self.array._async_array.store_path.store.exists(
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


class ZarrShardReaderV1(ReaderCommon):
    """Reads a committed shard (or, for salvage, the complete episodes of a temp one).

    Whole chunks are read and decoded, and the last ones kept per field (about 4 MB of decoded data per
    field, never less than one chunk), so reading rows in order or chunk by chunk costs one decode each.
    """

    def __init__(self, path, schema: FrameSchema | None = None, *, allow_incomplete: bool = False,
                 cache_bytes_per_field: int = CACHE_BYTES_PER_FIELD):
        p = Path(path)
        self.path = str(p)
        if not p.is_dir() or not (p / "zarr.json").is_file():
            raise CorruptShardError(f"{p}: not a zarr shard (no zarr.json)")
        try:
            with extensions_ok():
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

    def array(self, name: str) -> zarr.Array:
        if name not in self._arrays:
            if name not in self.schema:
                raise SchemaError(f"shard has no field {name!r}")
            try:
                with extensions_ok():
                    self._arrays[name] = self._group[name]
            except Exception as e:
                raise CorruptShardError(f"{self.path}: field {name!r} unreadable ({type(e).__name__}: {e})") from None
        return self._arrays[name]

    def chunk_rows(self, name: str) -> int:
        return self.array(name).chunks[0]

    def field_nbytes(self) -> dict[str, int]:
        """Stored bytes per field (its chunk files)."""
        return {spec.name: dir_nbytes(Path(self.path) / spec.name) for spec in self.schema}

    @property
    def block_rows(self) -> int:
        """Frames per chunk of the big fields: read this many consecutive rows and every chunk is used whole."""
        return int(self.meta.get("block_rows", BLOCK_ROWS))

    @property
    def stats(self) -> dict | None:
        """None: a v1 shard stores no statistics (finalize computes them in a streaming pass)."""
        return None

    # ---------------------------------------------------------------- chunked reads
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

    def fill_tasks(self, names, rows, out: dict, out_pos) -> None:
        """None: a v1 read is chunk_tasks (whole chunks, cached) then read_fields."""
        return None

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
        name = Path(self.path).name
        n = self._num_frames
        problems = self._coverage_problems(name)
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
                problems += self._mixed_episode_ids(name, self.read_field("episode_id"))
            except CorruptShardError:
                pass
        return problems

    def close(self) -> None:
        self._cache.clear()
        self._arrays.clear()
        self._decoders.clear()


def salvage_v1_shard(path, shards_dir, new_shard_id: str, schema: FrameSchema | None = None) -> ShardInfo | None:
    """Write every complete, readable episode of a damaged or temp shard into a fresh committed shard."""
    try:
        reader = ZarrShardReaderV1(path, allow_incomplete=True)
    except (CorruptShardError, SchemaError):
        return None
    if schema is not None and [f.to_dict() for f in schema] != [f.to_dict() for f in reader.schema]:
        raise SchemaError(f"{path}: shard fields differ from the dataset schema")
    writer = ZarrShardWriterV1(shards_dir, new_shard_id, reader.schema)

    def copy_intact() -> None:
        for rec in reader.episodes:
            try:
                copy_episode(reader, rec, writer, reader.schema)
            except CorruptShardError:
                continue  # this episode has a damaged chunk: it stays in the quarantined original

    return commit_salvaged(writer, copy_intact)
