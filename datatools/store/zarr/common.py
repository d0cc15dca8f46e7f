"""What both Zarr shard versions share: the attribute key, zarr's event loop, image bytes, the group check.

A drivekit Zarr shard is one Zarr v3 group whose attributes (under `drivekit`) record the shard version,
the frame schema and the complete episodes; `group_meta` reads them without zarr and says which version
wrote the shard. The v1 modules (v1_writer, v1_reader) and the v2 modules (v2_layout, v2_writer,
v2_reader) import this one, never each other; shard.py picks the version.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
from zarr.core.sync import sync

from schemas import CorruptShardError, FrameSchema, SchemaError, UnknownVersionError

from ..base import EncodedImage, EpisodeMeta, EpisodeOutcome, EpisodeRecord
from ..formats import tmp_name
from ..identity import identity_fields

FORMAT = "zarr"
ATTR_KEY = "drivekit"
SHARD_VERSION_V2 = 2
READABLE_SHARD_VERSIONS = (1, SHARD_VERSION_V2)
CACHE_BYTES_PER_FIELD = 4 << 20


@contextlib.contextmanager
def extensions_ok():
    """vlen-bytes and consolidated metadata are zarr-python extensions of v3 that zarr warns about on every
    use: any zarr v3 client reads the numeric arrays; the image byte arrays need zarr-python (or a client
    that knows its vlen-bytes codec), and a client without consolidated metadata reads each zarr.json."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*does not have a Zarr V3 specification.*")
        warnings.filterwarnings("ignore", message=r".*Consolidated metadata is currently not part.*")
        yield


def gather(coros, return_exceptions: bool = False):
    """Run zarr coroutines concurrently in one trip to zarr's event loop (one sync call per batch).

    Every coroutine finishes before this returns, also when one fails: a write still in flight after an
    error (disk full) would otherwise recreate files in a temp shard that is being removed."""
    coros = list(coros)
    if not coros:
        return []

    async def run():
        results = await asyncio.gather(*coros, return_exceptions=True)
        if any(isinstance(r, BaseException) for r in results):
            # zarr's own gathers do not cancel their siblings when one fails: an array's metadata write may fail
            # (disk full) while its parent group's zarr.json is still being written, and would land after the
            # caller removed the temp shard. Wait for those orphaned tasks too.
            me = asyncio.current_task()
            orphans = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
            if orphans:
                await asyncio.wait(orphans, timeout=10)
        return results

    with extensions_ok():  # zarr re-serialises metadata (and warns) on resize and attribute updates
        results = sync(run())
    if not return_exceptions:
        for r in results:
            if isinstance(r, BaseException):
                raise r
    return results


def dir_nbytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.stat(os.path.join(root, f)).st_size
            except FileNotFoundError:
                pass
    return total


def read_json(path: Path) -> dict:
    return json.loads(path.read_bytes())


def group_meta(p: Path) -> dict:
    if not p.is_dir() or not (p / "zarr.json").is_file():
        raise CorruptShardError(f"{p}: not a zarr shard (no zarr.json)")
    try:
        doc = read_json(p / "zarr.json")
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



class WriterCommon:
    """The parts of the v1 and v2 writers that are the same: the temp shard's place and episode bookkeeping."""

    format = FORMAT

    def _place(self, shards_dir, shard_id: str, schema: FrameSchema, jpeg_quality: int | None,
               png_compression: int) -> None:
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

    def _start_empty(self) -> None:
        """No episode yet: the bookkeeping that _begin, commit and abort read; the temp shard marked incomplete."""
        self._records: list[EpisodeRecord] = []
        self._open: EpisodeMeta | None = None
        self._ep_start = 0
        self._n = 0
        self._done = False
        self._write_attrs(complete=False)

    @property
    def num_frames(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        return dir_nbytes(self.final_path if self._done else self.path)

    @property
    def episodes(self) -> list[EpisodeRecord]:
        return list(self._records)

    def _begin(self, meta: EpisodeMeta) -> None:
        if self._open is not None:
            raise SchemaError(f"episode {self._open.episode_id!r} is still open; end or abort it first")
        if any(r.meta.episode_id == meta.episode_id for r in self._records):
            raise SchemaError(f"episode {meta.episode_id!r} is already in shard {self.shard_id}")
        self._open = meta
        self._ep_start = self._n

    def _record_episode(self, outcome: EpisodeOutcome) -> EpisodeRecord:
        """The open episode's frames are flushed: record it, and mark the temp shard with it."""
        rec = EpisodeRecord(self._open, outcome, self._ep_start, self._n - self._ep_start)
        self._records.append(rec)
        self._open = None
        self._ep_start = self._n
        self._write_attrs(complete=False)
        return rec

    def abort(self) -> None:
        """Discard the whole temp shard."""
        if not self._done:
            shutil.rmtree(self.path, ignore_errors=True)
            self._done = True


class ReaderCommon:
    """The parts of the v1 and v2 readers that are the same: row arguments, single-field and frame reads."""

    format = FORMAT

    @property
    def num_frames(self) -> int:
        return self._num_frames

    @property
    def identity(self) -> dict:
        """The `drivekit.dataset` group attribute's dataset id and schema hash ({} when not stamped)."""
        return identity_fields(self.meta.get("dataset"))

    def _rows(self, rows) -> np.ndarray:
        if rows is None:
            return np.arange(self._num_frames)
        if isinstance(rows, slice):
            return np.arange(self._num_frames)[rows]
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self._num_frames):
            raise IndexError(f"rows out of range for shard with {self._num_frames} frames")
        return rows

    def read_field(self, name: str, rows=None, *, encoded: bool = False):
        return self.read_fields([name], rows, encoded=encoded)[name]

    def read_encoded(self, name: str, rows=None) -> list[EncodedImage]:
        return self.read_field(name, rows, encoded=True)

    ITER_BLOCK: int | None = None  # frames per read of iter_frames (None: block_rows)

    def iter_frames(self, *, encoded: bool = False, block: int | None = None):
        """Frames in row order, read block by block (one concurrent read per block)."""
        block = block or self.ITER_BLOCK or self.block_rows
        names = self.schema.names
        for start in range(0, self._num_frames, block):
            rows = np.arange(start, min(start + block, self._num_frames))
            vals = self.read_fields(names, rows, encoded=encoded)
            for i in range(len(rows)):
                yield {k: v[i] for k, v in vals.items()}

    def read_frame(self, row: int, *, encoded: bool = False) -> dict:
        vals = self.read_fields(self.schema.names, [row], encoded=encoded)
        return {k: v[0] for k, v in vals.items()}

    def _coverage_problems(self, name: str) -> list[str]:
        """Episode records that do not tile rows 0..num_frames in order."""
        problems = []
        expect = 0
        for rec in self.episodes:
            if rec.start_row != expect:
                problems.append(f"{name}: episode {rec.meta.episode_id} starts at row {rec.start_row}, "
                                f"expected {expect}")
            expect = rec.start_row + rec.num_frames
        if expect != self._num_frames:
            problems.append(f"{name}: episodes cover {expect} rows but the shard records {self._num_frames} frames")
        return problems

    def _mixed_episode_ids(self, name: str, ids: list[str]) -> list[str]:
        out = []
        for rec in self.episodes:
            got = set(ids[rec.start_row:rec.start_row + rec.num_frames])
            if got and got != {rec.meta.episode_id}:
                out.append(f"{name}: rows of episode {rec.meta.episode_id} hold episode ids {sorted(got)}")
        return out

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def commit_salvaged(writer, copy_into_writer) -> "ShardInfo | None":
    """Salvage's last step, the same for every shard version: `copy_into_writer()` copies what is intact into
    `writer`; then the new shard is committed, or aborted (and None returned) if nothing was copied. On any error
    the temp shard is removed and the error raised."""
    try:
        copy_into_writer()
        if not writer.episodes:
            writer.abort()
            return None
        return writer.commit()
    except BaseException:
        writer.abort()
        raise
