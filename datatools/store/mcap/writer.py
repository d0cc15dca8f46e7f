"""MCAP shards: the writer (the file layout is in this package's docstring).

Messages are written in log-time order through the ``mcap`` library's Writer; an episode is complete once
its ``drivekit.episode`` metadata record is on disk. A shard with aborted episodes is rewritten at commit
without them (salvage.salvage_into, with a fresh writer of this class).
"""
from __future__ import annotations

import errno
import functools
import json
import os
import uuid
from pathlib import Path

import zstandard
from mcap.writer import CompressionType, LIBRARY_IDENTIFIER, Writer
from mcap_protobuf.schema import register_schema

from schemas.errors import CorruptShardError, DrivekitError, FrameValueError, SchemaError, StorageFullError
from schemas.frame import FrameSchema
from schemas.manifest import SHARD_VERSION, TMP_PREFIX
from ..base import EncodedImage, EpisodeMeta, EpisodeOutcome, EpisodeRecord, ShardInfo
from .channels import FRAME_TOPIC, ChannelPlan, FrameRecordTopic, ImageTopic
from .salvage import salvage_into
from .scan import (EPISODE_ABORTED_META, EPISODE_BEGIN_META, EPISODE_META, EPISODES_META, RECORDS_ATTACHMENT,
                   SHARD_META)

EPISODE_GAP_NS = 1_000_000_000
RECORDS_MEDIA_TYPE = "application/x-ndjson+zstd"
DEFAULT_CHUNK_SIZE = 4 << 20
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class ShardStateError(DrivekitError):
    """A writer method was called out of order (write_frame before begin_episode, commit mid-episode...)."""


def _disk_guard(method):
    """Turn a full disk into StorageFullError after discarding the temp file (committed shards stay intact)."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except OSError as e:
            if e.errno != errno.ENOSPC:
                raise
            self.abort()
            raise StorageFullError(f"disk full while writing shard {self.shard_id}; the partial shard was "
                                   "discarded, committed shards are intact") from None

    return wrapper


def _is_encoded(value) -> bool:
    return isinstance(value, (EncodedImage, bytes, bytearray, memoryview))


class McapShardWriter:
    """Writes whole episodes into ``shards_dir/.tmp-<uuid>-<shard_id>``; commit() renames it to ``shard_id``.

    Options: ``chunk_size`` (bytes of uncompressed messages per chunk), ``compression`` ("zstd", "lz4",
    "none"), ``jpeg_quality`` (default: the schema's), ``validate`` (check every frame against the schema).
    Image fields take an RGB array or an EncodedImage (stored as it is when its codec is the field's).
    """

    format = "mcap"

    def __init__(self, shards_dir: Path, shard_id: str, schema: FrameSchema, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = "zstd", jpeg_quality: int | None = None, validate: bool = True,
                 identity: dict | None = None, **unknown):
        if unknown:
            raise SchemaError(f"unknown MCAP writer option(s): {', '.join(sorted(unknown))}")
        if not shard_id.endswith(".mcap") or "/" in shard_id or os.sep in shard_id or shard_id.startswith("."):
            raise SchemaError(f"MCAP shard id must be a plain file name ending in .mcap, got {shard_id!r}")
        if compression not in COMPRESSIONS:
            raise SchemaError(f"unknown MCAP compression {compression!r}; known: {', '.join(COMPRESSIONS)}")
        self.shards_dir = Path(shards_dir)
        self.shard_id = shard_id
        self.schema = schema
        self.plan = ChannelPlan(schema, jpeg_quality)
        self.validate = validate
        self.final_path = self.shards_dir / shard_id
        if self.final_path.exists():
            raise ShardStateError(f"shard {self.final_path} already exists")
        self.tmp_path = self.shards_dir / f"{TMP_PREFIX}{uuid.uuid4().hex}-{shard_id}"
        self._file = open(self.tmp_path, "xb")
        self._done = False
        self._episodes: list[EpisodeRecord] = []
        self._open: EpisodeMeta | None = None
        self._rows = 0  # rows in complete episodes
        self._ep_rows = 0
        self._base = EPISODE_GAP_NS
        self._last_log_time = 0
        self._aborted_any = False
        self._pending_records: list[bytes] = []
        try:
            self._mcap = Writer(self._file, chunk_size=chunk_size, compression=COMPRESSIONS[compression],
                                enable_crcs=True, enable_data_crcs=True)
            self._mcap.start(profile="", library=f"drivekit-shard/{SHARD_VERSION} {LIBRARY_IDENTIFIER}")
            self._channel_ids = self._register_channels()
            self._mcap.add_metadata(SHARD_META, {
                "shard_version": str(SHARD_VERSION), "format": self.format,
                "frame_schema": json.dumps(schema.to_dict()), "channels": json.dumps(self._channel_ids),
                **{k: str(v) for k, v in (identity or {}).items()}})  # datatools.store.identity
        except BaseException:
            self.abort()
            raise

    def _register_channels(self) -> dict[str, int]:
        schema_ids: dict[str, int] = {}
        ids = {}
        for t in self.plan.topics:
            if t.schema_name not in schema_ids:
                if isinstance(t, FrameRecordTopic):
                    schema_ids[t.schema_name] = self._mcap.register_schema(
                        t.schema_name, "jsonschema", json.dumps(t.json_schema()).encode())
                else:
                    schema_ids[t.schema_name] = register_schema(self._mcap, t.message_class)
            encoding = "json" if isinstance(t, FrameRecordTopic) else "protobuf"
            ids[t.topic] = self._mcap.register_channel(t.topic, encoding, schema_ids[t.schema_name],
                                                       {"drivekit.fields": ",".join(t.fields)})
        return ids

    # ------------------------------------------------------------------ episodes
    @property
    def num_frames(self) -> int:
        """Frames written so far, the open episode's included."""
        return self._rows + self._ep_rows

    @property
    def episodes(self) -> list[EpisodeRecord]:
        """The complete episodes written so far."""
        return list(self._episodes)

    @property
    def nbytes(self) -> int:
        """Bytes in the temp file so far (the chunk being filled, at most chunk_size, is not counted)."""
        return self.final_path.stat().st_size if self._done and self.final_path.exists() else self._file.tell()

    def _check_writable(self):
        if self._done:
            raise ShardStateError(f"shard {self.shard_id} is already committed or aborted")

    @_disk_guard
    def begin_episode(self, meta: EpisodeMeta) -> None:
        self._check_writable()
        if self._open is not None:
            raise ShardStateError(f"begin_episode({meta.episode_id!r}) while episode {self._open.episode_id!r} "
                                  "is open: end_episode or abort_episode first")
        if any(e.meta.episode_id == meta.episode_id for e in self._episodes):
            raise ShardStateError(f"episode {meta.episode_id!r} is already in shard {self.shard_id}")
        self._mcap.flush()
        self._mcap.add_metadata(EPISODE_BEGIN_META, {"episode_id": meta.episode_id, "start_row": str(self._rows)})
        self._open = meta
        self._ep_rows = 0
        self._pending_records = []
        if meta.start_unix_ns > 0:  # wall-clock time; never before what the shard already holds
            self._base = max(int(meta.start_unix_ns), self._last_log_time + 1)

    @_disk_guard
    def write_frame(self, frame: dict) -> None:
        self._check_writable()
        if self._open is None:
            raise ShardStateError("write_frame before begin_episode")
        if self.validate:
            self._validate(frame)
        row = self.num_frames
        log_time = max(self._base + int(frame["t_ns"]), self._last_log_time + 1)
        # encode everything before adding anything, so a bad value leaves no half frame behind
        payloads = [(t.topic, t.encode(frame, row, log_time)) for t in self.plan.topics if t.present(frame)]
        for topic, payload in payloads:
            self._add(topic, log_time, row, payload)
        self._ep_rows += 1
        self._last_log_time = log_time

    def _validate(self, frame: dict) -> None:
        encoded = {k for k, v in frame.items() if _is_encoded(v)}
        for k in encoded:
            if not isinstance(self.plan.by_field.get(k), ImageTopic):
                raise FrameValueError(f"field {k!r} holds encoded bytes; only image fields take them")
        missing = [s.name for s in self.schema.required() if frame.get(s.name) is None]
        if missing:
            raise FrameValueError(f"frame is missing field {missing[0]!r}")
        self.schema.validate({k: v for k, v in frame.items() if k not in encoded and v is not None}, partial=True)
        if frame["episode_id"] != self._open.episode_id:
            raise FrameValueError(f"frame of episode {frame['episode_id']!r} written into episode "
                                  f"{self._open.episode_id!r}")

    def _add(self, topic: str, log_time: int, row: int, payload: bytes) -> None:
        if topic == FRAME_TOPIC:
            self._pending_records.append(payload)
        self._mcap.add_message(self._channel_ids[topic], log_time, payload, log_time, row)

    @_disk_guard
    def end_episode(self, outcome: EpisodeOutcome) -> EpisodeRecord:
        self._check_writable()
        if self._open is None:
            raise ShardStateError("end_episode without begin_episode")
        self._mcap.flush()  # the chunks of this episode end here
        self._mcap.add_attachment(self._last_log_time, self._last_log_time, RECORDS_ATTACHMENT + self._open.episode_id,
                                  RECORDS_MEDIA_TYPE, zstandard.compress(b"\n".join(self._pending_records)))
        record = EpisodeRecord(self._open, outcome, self._rows, self._ep_rows)
        self._mcap.add_metadata(EPISODE_META, {"record": json.dumps(record.to_dict())})
        self._file.flush()  # a killed collector keeps this episode (salvage finds it)
        self._episodes.append(record)
        self._close_episode()
        self._rows += record.num_frames
        return record

    @_disk_guard
    def abort_episode(self) -> None:
        if self._done or self._open is None:
            return
        self._mcap.flush()
        self._mcap.add_metadata(EPISODE_ABORTED_META, {"episode_id": self._open.episode_id,
                                                       "frames": str(self._ep_rows)})
        self._aborted_any = self._aborted_any or self._ep_rows > 0
        self._close_episode()

    def _close_episode(self):
        self._open = None
        self._ep_rows = 0
        self._pending_records = []
        self._base = self._last_log_time + EPISODE_GAP_NS

    # ------------------------------------------------------------------ copying (salvage)
    def copy_message(self, topic: str, log_time: int, row: int, payload: bytes) -> None:
        """Add an already encoded message of the open episode under a new row number."""
        if topic == FRAME_TOPIC:
            doc = json.loads(bytes(payload))
            doc["row"] = row
            payload = json.dumps(doc, separators=(",", ":")).encode()
            self._ep_rows += 1
        self._add(topic, log_time, row, bytes(payload))
        self._last_log_time = max(self._last_log_time, log_time)

    # ------------------------------------------------------------------ commit / abort
    @_disk_guard
    def commit(self) -> ShardInfo:
        self._check_writable()
        if self._open is not None:
            raise ShardStateError(f"commit with episode {self._open.episode_id!r} still open: "
                                  "end_episode or abort_episode first")
        self._mcap.add_metadata(EPISODES_META, {"episodes": json.dumps([e.to_dict() for e in self._episodes])})
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        if self._aborted_any:
            # aborted frames are in the temp file: keep only the complete episodes
            info = salvage_mcap_shard(self.tmp_path, self.shards_dir, self.shard_id, self.schema)
            if info is None or [e.to_dict() for e in info.episodes] != [e.to_dict() for e in self._episodes]:
                raise CorruptShardError(f"rewriting {self.tmp_path.name} without its aborted episodes lost data; "
                                        "the temp file is kept")
            self.tmp_path.unlink()
            self._done = True
            return info
        if self.final_path.exists():
            raise ShardStateError(f"shard {self.final_path} appeared while writing; the temp file is kept")
        os.replace(self.tmp_path, self.final_path)
        _fsync_dir(self.shards_dir)
        self._done = True
        return ShardInfo(self.shard_id, self.format, self._rows, self.final_path.stat().st_size, list(self._episodes))

    def abort(self) -> None:
        """Discard the shard: close and delete the temp file. Safe to call twice."""
        if self._done:
            return
        self._done = True
        try:
            self._file.close()
        except OSError:
            pass
        self.tmp_path.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def salvage_mcap_shard(path, shards_dir, new_shard_id: str, schema: FrameSchema | None) -> ShardInfo | None:
    """Copy every complete episode of a truncated, temp or damaged MCAP file into a new committed shard
    `shards_dir/new_shard_id` (see salvage.salvage_into); None, writing nothing, when none is complete."""
    return salvage_into(path, lambda s: McapShardWriter(Path(shards_dir), new_shard_id, s), schema)
