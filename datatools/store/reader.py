"""open_dataset(root) -> DatasetReader: the manifest, the tables, and frames by global row.

A global row is a row of index.parquet. Reads of many rows are grouped by shard, and the chunks every
shard needs are fetched in one concurrent trip before any is decoded into the answer.
"""
from __future__ import annotations

import os
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from schemas import CorruptShardError, FrameSchema, SchemaError

from .base import IMAGE_CODECS, ShardReader
from .formats import open_shard
from .identity import identity_mismatch
from .index import build_tables, read_tables, shards_stamp, trim_mask
from .location import DatasetLocation
from .values import alloc_output, check_field_list, run_tasks


def _stale(episodes: pa.Table | None, index: pa.Table | None, shards: list[str]) -> bool:
    """The stored tables do not describe exactly the committed shards."""
    if episodes is None or index is None:
        return True
    indexed = set(episodes["shard"].to_pylist())
    return indexed != set(shards) or not set(pc.unique(index["shard"]).to_pylist()) <= indexed


def _stamp_matches(loc, manifest, episodes: pa.Table | None, index: pa.Table | None) -> bool:
    """The tables were built by finalize from this very shards/ folder, untouched since: the folder time
    recorded with them equals the folder's time now (a local root; one stat, no listing)."""
    if episodes is None or index is None:
        return False
    recorded = (manifest.stats.get("index") or {}).get("shards_mtime_ns")
    return isinstance(recorded, int) and recorded == shards_stamp(loc)


class DatasetReader:
    """A dataset root opened for reading: the manifest, the tables, and frames by global row (datatools.read
    wraps it as the torch dataset)."""

    def __init__(self, root, cache_dir=None):
        self.loc = DatasetLocation(root, cache_dir)
        self.root = self.loc.url
        self.manifest = self.loc.read_manifest()
        self.schema: FrameSchema = self.manifest.frame_schema
        check_field_list(self.manifest.schema, self.schema, f"{self.root}/dataset.json")
        episodes, index = read_tables(self.loc)
        self._readers = {}
        # how the tables were found to describe the shards: "stamp" (shards/ unchanged since they were built:
        # nothing listed or opened, so open costs the same for 10 shards or 10,000), "listed" (checked
        # against a listing of shards/), "rebuilt" (missing or out of date: rebuilt in memory from the shards)
        self.tables_checked = "stamp" if _stamp_matches(self.loc, self.manifest, episodes, index) else "listed"
        if self.tables_checked == "listed":
            shards = self.loc.committed_shards()
            if _stale(episodes, index, shards):
                if index is not None or shards:
                    warnings.warn(f"{self.root}: index is missing or out of date; rebuilt in memory "
                                  "(run `drivekit index ROOT --rebuild` to store it)", stacklevel=3)
                readers = [(n, self._open_own(n)) for n in shards]
                episodes, index = build_tables(readers, self.schema)
                self._readers = dict(readers)
                self.tables_checked = "rebuilt"
        self.episodes: pa.Table = episodes
        self.index: pa.Table = index
        shard_col = index["shard"].combine_chunks().dictionary_encode() if index.num_rows else None
        self.shard_names: list[str] = shard_col.dictionary.to_pylist() if shard_col is not None else []
        self.shard_of = (shard_col.indices.to_numpy().astype(np.int32) if shard_col is not None
                         else np.zeros(0, np.int32))
        self.row = index["row"].to_numpy()
        self.frame = index["frame"].to_numpy()
        self.frames_to_end = index["frames_to_end"].to_numpy()
        self._pid = os.getpid()

    def __len__(self) -> int:
        return self.index.num_rows

    def __repr__(self) -> str:
        return (f"DatasetReader({self.root!r}: {self.manifest.format}, {self.episodes.num_rows} episodes, "
                f"{len(self)} frames, {len(self.shard_names)} shards)")

    # ---------------------------------------------------------------- shards
    def reader(self, shard: str | int) -> ShardReader:
        """The open reader of a shard (opened lazily, once per process: DataLoader workers open their own)."""
        if os.getpid() != self._pid:
            self._readers, self._pid = {}, os.getpid()
        name = self.shard_names[shard] if isinstance(shard, (int, np.integer)) else shard
        if name not in self._readers:
            self._readers[name] = self._open_own(name)
        return self._readers[name]

    def _open_own(self, name: str):
        """Open a shard, refusing one that carries another dataset's identity (datatools.store.identity)."""
        r = open_shard(self.loc.shard_path(name), self.schema)
        if (why := identity_mismatch(self.manifest, r)) is not None:
            r.close()
            raise CorruptShardError(f"{self.root}: shards/{name} {why}; `drivekit repair {self.root}` "
                                    "quarantines it")
        return r

    def block_rows(self, shard: str | int) -> int:
        return int(self.reader(shard).block_rows)

    def close(self) -> None:
        for r in self._readers.values():
            r.close()
        self._readers = {}

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_readers"] = {}
        return d

    # ---------------------------------------------------------------- reads
    def _check_rows(self, rows) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        n = len(self)
        if rows.size and (rows.min() < -n or rows.max() >= n):
            raise IndexError(f"row out of range for a dataset of {n} frames")
        return np.where(rows < 0, rows + n, rows)

    def read_fields(self, names, rows, *, keep_float16: bool = False, out: dict | None = None) -> dict:
        """{name: values for `rows`}; arrays stacked on a leading axis, strings as lists, in row order (any
        order, repeats allowed).

        keep_float16: f16 fields come back as stored (float16) instead of cast to float32, which halves
        their bytes on the way to the GPU; the values are identical.
        out: {name: array of len(rows) rows} to read into instead of new arrays (DriveDataset reads a batch
        into shared memory this way); a name it lacks gets a new one. Format v2 decodes big frames straight
        into their rows."""
        names = list(names)
        specs = [self.schema[n] for n in names]  # SchemaError for an unknown field
        rows = self._check_rows(rows)
        shards = self.shard_of[rows]
        groups = [(int(s), np.flatnonzero(shards == s)) for s in np.unique(shards)]
        out = dict(out or {})
        for spec in specs:
            if spec.name not in out:
                out[spec.name] = alloc_output(spec, len(rows), keep_float16=keep_float16)
        tasks, later = [], []
        for s, pos in groups:
            r, rows_s = self.reader(s), self.row[rows[pos]]
            fill = r.fill_tasks(names, rows_s, out, pos)
            if fill is None:
                tasks += r.chunk_tasks(names, rows_s)
                later.append((r, rows_s, pos))
            else:
                tasks += fill
        run_tasks(tasks)  # every shard's read (or its missing chunks), concurrently
        for r, rows_s, pos in later:
            r.read_fields(names, rows_s, out=out, out_pos=pos)
        return {n: out[n] for n in names}

    def read_field(self, name: str, rows):
        return self.read_fields([name], rows)[name]

    def read_frame(self, i: int) -> dict:
        return {k: v[0] for k, v in self.read_fields(self.schema.names, [i]).items()}

    def episode_rows(self, episode_id: str) -> np.ndarray:
        """Global rows of an episode, in frame order."""
        ids = self.index["episode_id"].to_numpy(zero_copy_only=False)
        rows = np.flatnonzero(ids == episode_id)
        if rows.size == 0:
            raise SchemaError(f"{self.root}: no episode {episode_id!r}")
        return rows[np.argsort(self.frame[rows], kind="stable")]

    def episode_frames(self, episode_id: str, fields=None, block: int = 16):
        """Frames of one episode in order (dicts of `fields`, default all)."""
        names = list(fields or self.schema.names)
        rows = self.episode_rows(episode_id)
        for start in range(0, len(rows), block):
            vals = self.read_fields(names, rows[start:start + block])
            for i in range(len(rows[start:start + block])):
                yield {k: v[i] for k, v in vals.items()}

    def trimmed_rows(self, drop_before_collision: int = 10, stuck_tail: int = 5) -> np.ndarray:
        return np.flatnonzero(trim_mask(self.index, self.episodes, drop_before_collision, stuck_tail))

    def image_fields(self) -> list[str]:
        return [f.name for f in self.schema if f.codec in IMAGE_CODECS]


def open_dataset(root, cache_dir=None) -> DatasetReader:
    return DatasetReader(root, cache_dir)


def trimmed_index(root, drop_before_collision: int = 10, stuck_tail: int = 5) -> pa.Table:
    """index.parquet rows left after outcome trimming, with their global row in a `global_row` column."""
    ds = root if isinstance(root, DatasetReader) else open_dataset(root)
    rows = ds.trimmed_rows(drop_before_collision, stuck_tail)
    return ds.index.take(rows).append_column("global_row", pa.array(rows, pa.int64()))
