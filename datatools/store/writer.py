"""DatasetWriter: validated frames -> whole-episode shards under a dataset root; finalize_dataset: the tables.

Each worker process owns one DatasetWriter and writes its own shards (ids `w<worker>-<seq>-<uuid8>`);
nothing is shared between workers but dataset.json, which every writer creates identically or checks.
`finalize_dataset` (run once, after the workers) rebuilds index.parquet and episodes.parquet from the
committed shards and updates the manifest counts.
"""
from __future__ import annotations

import json
import logging
import shutil
import tempfile
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from schemas import (EPISODES_NAME, INDEX_NAME, MANIFEST_VERSION, OUTCOMES, SHARDS_DIR, CorruptShardError,
                     DatasetManifest, DatasetNotFoundError, FrameSchema, FrameValueError, SchemaError,
                     TeacherMismatchError, UnknownVersionError)

from .base import EpisodeMeta, EpisodeOutcome, ShardInfo
from .formats import FORMATS, format_available, open_shard, parse_shard_id
from .identity import dataset_identity, identity_mismatch, new_dataset_id
from .index import build_tables, shards_stamp, storage_summary
from .location import DatasetLocation
from .lock import holds_root_lock
from .sink import EncoderThread, InlineEncoder, ShardSink
from .stats import ShardStats, shard_stats
from .writer_process import EncoderProcess

DEFAULT_MAX_SHARD_FRAMES = 2048
DEFAULT_MAX_SHARD_BYTES = 1 << 30
ENCODERS = ("inline", "thread", "process")


def _canonical(d: dict) -> dict:
    return json.loads(json.dumps(d))


def _same_schema(stored: dict, ours: dict) -> bool:
    """A stored schema equals ours once read back: one written before a config key existed (max_objects)
    takes that key's default for old data, as FrameSchema.from_dict gives it."""
    try:
        return _canonical(FrameSchema.from_dict(stored).to_dict()) == ours
    except Exception:
        return False


class DatasetWriter:
    """Validated frames in, whole-episode shards out.

    with DatasetWriter(root, schema, format="zarr", worker=0) as w:
        w.begin_episode(EpisodeMeta(...)); w.write_frame(frame); ...; w.end_episode(EpisodeOutcome(...))

    A frame failing validation (NaN, shape, dtype) raises FrameValueError naming the field and is not
    written; the episode stays open, so the caller may go on or abort_episode(). A shard is rolled at an
    episode end once it holds `max_shard_frames` frames or `max_shard_bytes` bytes.

    encoder   where frames are encoded and written (sink.py): "inline" in the caller; "thread" on a background
              thread; "process" in a child process (local roots; a remote root falls back to the thread),
              which is what keeps a collector's logging overhead small (bench/collect.py)
    """

    def __init__(self, root, schema: FrameSchema, format: str = "zarr", worker: int = 0, *,
                 max_shard_frames: int = DEFAULT_MAX_SHARD_FRAMES,
                 max_shard_bytes: int | None = DEFAULT_MAX_SHARD_BYTES,
                 teacher_sha256: str | None = None, teacher: dict | None = None, sim: dict | None = None,
                 collector: dict | None = None, fps: float = 2.0, description: str = "", encoder: str = "inline",
                 max_queued_frames: int = 32, shard_options: dict | None = None, finalize_on_close: bool = True,
                 staging_dir: str | None = None):
        if format not in FORMATS:
            raise SchemaError(f"unknown shard format {format!r}; known: {', '.join(FORMATS)}")
        if not format_available(format):
            raise SchemaError(f"shard format {format!r} is not available in this drivekit build")
        self.loc = DatasetLocation(root)
        self.schema = schema
        self.format = format
        self.worker = int(worker)
        self.finalize_on_close = finalize_on_close
        shard_options = dict(shard_options or {})
        new_version = shard_options.get("format_version", MANIFEST_VERSION) if format == "zarr" else MANIFEST_VERSION
        self.format_version = self._ensure_manifest(DatasetManifest(
            format=format, schema=_canonical(schema.to_dict()), teacher_sha256=teacher_sha256,
            teacher=teacher or {}, sim=sim or {}, collector=collector or {}, fps=fps, description=description,
            version=new_version))
        if format == "zarr":  # a dataset written as format v1 is extended as v1 (`drivekit migrate` upgrades it)
            shard_options.setdefault("format_version", self.format_version)
        if not (format == "zarr" and shard_options.get("format_version") == 1):  # (v1 shards carry no identity)
            shard_options.setdefault("identity", self.identity)
        if self.loc.is_local:
            self._staging = None
            shards_dir = self.loc.local_root / SHARDS_DIR
            on_commit = lambda info: None  # noqa: E731
        else:
            self._staging = Path(tempfile.mkdtemp(prefix="drivekit-staging-", dir=staging_dir))
            shards_dir = self._staging / SHARDS_DIR
            on_commit = self._upload
        shards_dir.mkdir(parents=True, exist_ok=True)
        self._sink = ShardSink(shards_dir, schema, format, self.worker, self._next_seq(), max_shard_frames,
                                max_shard_bytes, shard_options, on_commit)
        if encoder not in ENCODERS:
            raise SchemaError(f"encoder must be 'inline', 'thread' or 'process', not {encoder!r}")
        if encoder == "process" and self.loc.is_local:
            self._encoder = EncoderProcess(self._sink, max_queued_frames)
        elif encoder != "inline":
            self._encoder = EncoderThread(self._sink, max_queued_frames)
        else:
            self._encoder = InlineEncoder(self._sink)
        self._episode: EpisodeMeta | None = None
        self._closed = False
        self.frames_written = 0

    # ---------------------------------------------------------------- setup
    def _ensure_manifest(self, m: DatasetManifest) -> int:
        """Create the manifest or check this writer fits the existing one; returns the dataset's format version."""
        try:
            have = self.loc.read_manifest()
        except DatasetNotFoundError:
            self.loc.makedirs(SHARDS_DIR)
            m.dataset_id = new_dataset_id()
            if self.loc.create_manifest(m):
                self.identity = dataset_identity(m)
                return m.version
            have = self.loc.read_manifest()  # another writer of this new dataset created it first
        if have.format != m.format:
            raise SchemaError(f"{self.loc}: dataset holds {have.format} shards; cannot add {m.format} shards")
        if _canonical(have.schema) != m.schema and not _same_schema(have.schema, m.schema):
            theirs = {f["name"]: f for f in have.schema.get("fields", [])}
            ours = {f["name"]: f for f in m.schema["fields"]}
            diff = sorted(set(theirs) ^ set(ours)) or sorted(k for k in ours if theirs.get(k) != ours[k])
            hint = f" (differs in {', '.join(diff[:5])})" if diff else " (configs differ)"
            raise SchemaError(f"{self.loc}: existing dataset.json has a different frame schema{hint}")
        if have.teacher_sha256 and m.teacher_sha256 and have.teacher_sha256 != m.teacher_sha256:
            raise TeacherMismatchError(f"{self.loc}: dataset features come from teacher {have.teacher_sha256[:12]}, "
                                       f"this writer has teacher {m.teacher_sha256[:12]}; write to a new root")
        self.identity = dataset_identity(have)
        return have.version

    def _next_seq(self) -> int:
        seqs = [p[1] for n in self.loc.committed_shards() if (p := parse_shard_id(n)) and p[0] == self.worker]
        return max(seqs) + 1 if seqs else 0

    def _upload(self, info: ShardInfo) -> None:
        local = self._sink.shards_dir / info.shard_id
        self.loc.upload_shard(local, info.shard_id)
        shutil.rmtree(local) if local.is_dir() else local.unlink()

    # ---------------------------------------------------------------- episodes
    def begin_episode(self, meta: EpisodeMeta) -> None:
        if self._closed:
            raise SchemaError("DatasetWriter is closed")
        if self._episode is not None:
            raise SchemaError(f"episode {self._episode.episode_id!r} is still open; end or abort it first")
        if not meta.episode_id:
            raise SchemaError("episode_id must be a non-empty string")
        meta = replace(meta, worker=self.worker)
        self._encoder.begin(meta)
        self._episode = meta

    def write_frame(self, frame: dict) -> None:
        if self._episode is None:
            raise SchemaError("write_frame called outside an episode (begin_episode first)")
        self.schema.validate(frame)
        if frame.get("episode_id", self._episode.episode_id) != self._episode.episode_id:
            raise FrameValueError(f"field 'episode_id' is {frame['episode_id']!r} but the open episode is "
                                  f"{self._episode.episode_id!r}")
        frame = self.schema.coerce(frame)
        if self._encoder.copies_frames:  # the caller may reuse its buffers once we return
            frame = {k: (np.array(v, copy=True) if isinstance(v, np.ndarray) else v) for k, v in frame.items()}
        self._encoder.frame(frame)
        self.frames_written += 1

    def end_episode(self, outcome: EpisodeOutcome) -> None:
        if self._episode is None:
            raise SchemaError("end_episode called with no open episode")
        if outcome.outcome not in OUTCOMES:
            raise SchemaError(f"unknown episode outcome {outcome.outcome!r}; known: {', '.join(OUTCOMES)}")
        self._encoder.end(outcome)
        self._episode = None

    def abort_episode(self) -> None:
        if self._episode is None:
            return
        self._encoder.abort_episode()
        self._episode = None

    # ---------------------------------------------------------------- lifecycle
    def flush(self) -> None:
        """Wait until the encoder has written everything queued (no-op for the inline encoder)."""
        self._encoder.wait()

    @property
    def committed(self) -> list[ShardInfo]:
        self.flush()
        return list(self._sink.committed)

    def close(self, finalize: bool | None = None) -> None:
        """Drop an unfinished episode, commit the current shard, and (by default) rebuild the tables."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._episode is not None:
                warnings.warn(f"episode {self._episode.episode_id!r} was not ended; it is not stored", stacklevel=2)
                self._encoder.abort_episode()
                self._episode = None
            self._encoder.close()
            self.flush()
        finally:
            self._encoder.stop()
            if self._staging is not None:
                shutil.rmtree(self._staging, ignore_errors=True)
        if self.finalize_on_close if finalize is None else finalize:
            finalize_dataset(self.loc.url)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
            return
        try:  # keep every complete episode; the open one is dropped
            self.close()
        except Exception:
            self._sink.discard()


# ------------------------------------------------------------------------------------------ finalize
@holds_root_lock("index --rebuild")
def finalize_dataset(root, cache_dir=None, on_shard=None, left_out: list | None = None,
                     stats: bool | None = None) -> DatasetManifest:
    """Rebuild index.parquet + episodes.parquet from the committed shards, update the manifest counts, and
    merge the per-field statistics (`stats.fields`).

    stats: merge per-field statistics; a shard that does not carry its own (v1 Zarr, MCAP) is read in a
    streaming pass. None (default): on for format-v2 datasets, off for v1 ones (whose every shard would be
    read: `drivekit index ROOT --rebuild` asks for it explicitly).
    A shard that cannot be opened is left out (named in a warning, and appended as "NAME (reason)" to
    `left_out` when given); `drivekit validate` reports it and `drivekit repair` salvages it.
    `on_shard("index", done, total)`, if given, after each shard opened."""
    loc = DatasetLocation(root, cache_dir)
    m = loc.read_manifest()
    schema = m.frame_schema
    readers, skipped = [], []
    stamp = shards_stamp(loc)  # before listing: a shard that moves in after this changes it again
    names = loc.committed_shards()
    for i, name in enumerate(names):
        if on_shard is not None:
            on_shard("index", i, len(names))
        try:
            reader = open_shard(loc.shard_path(name), schema)
        except (CorruptShardError, UnknownVersionError) as e:
            skipped.append(f"{name} ({e})")
            continue
        if (why := identity_mismatch(m, reader)) is not None:  # another dataset's shard: never indexed
            reader.close()
            skipped.append(f"{name} ({why}; `drivekit repair` quarantines it)")
            continue
        readers.append((name, reader))
    episodes, index = build_tables(readers, schema)
    if on_shard is not None:
        on_shard("index", len(names), len(names))
    want_stats = m.version >= 2 if stats is None else stats
    acc = ShardStats(schema) if want_stats else None
    for name, r in readers:
        if acc is not None:
            try:
                acc.merge(shard_stats(r, schema))
            except CorruptShardError as e:
                skipped.append(f"{name} (statistics: {e})")
    storage = storage_summary(loc, readers)
    for _, r in readers:
        r.close()
    loc.write_table(EPISODES_NAME, episodes)
    loc.write_table(INDEX_NAME, index)
    m.counts = {"episodes": episodes.num_rows, "frames": index.num_rows, "shards": len(readers)}
    outcomes = episodes["outcome"].to_pylist()
    m.stats = {**m.stats, "outcomes": {o: outcomes.count(o) for o in sorted(set(outcomes))}}
    # what open_dataset and info need without listing or opening shards: the shards/ folder's time when
    # these tables were built (open trusts them while it is unchanged) and the bytes on disk
    m.stats["index"] = {"shards_mtime_ns": stamp, **storage}
    if acc is not None:
        m.stats["fields"] = acc.summary()
    loc.write_manifest(m)
    logging.getLogger(__name__).info("index of %s rebuilt: %d episodes, %d frames, %d shards", loc.url,
                                     *m.counts.values())
    if skipped:
        warnings.warn("shards left out of the index: " + "; ".join(skipped), stacklevel=2)
        if left_out is not None:
            left_out.extend(skipped)
    return m
