"""Salvage of MCAP shards: copy every complete episode of a truncated, temp or damaged file into a new shard.

Two passes over the file with the tolerant record scan: the first finds the episodes whose end record is on
disk and whose chunks all pass their CRC, the second copies their messages as they are (no re-encoding)
into a fresh shard writer, renumbering rows from 0. The writer comes from the caller (`make_writer`), so
this module sits below the MCAP writer, which uses it to drop aborted episodes at commit.
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Callable, Protocol

from mcap.exceptions import McapError
from mcap.opcode import Opcode

from schemas.errors import CorruptShardError, DatasetNotFoundError, SchemaError
from schemas.frame import FrameSchema
from ..base import EpisodeRecord, ShardInfo
from .channels import ChannelPlan
from .scan import (EPISODE_ABORTED_META, EPISODE_BEGIN_META, EPISODE_META, SHARD_META, RecordScan, chunk_bytes,
                        iter_chunk_messages, parse_chunk, parse_metadata)


class CopyingWriter(Protocol):
    """What salvage needs of the writer it copies into (McapShardWriter)."""

    @property
    def num_frames(self) -> int: ...

    def begin_episode(self, meta) -> None: ...

    def copy_message(self, topic: str, log_time: int, row: int, payload: bytes) -> None: ...

    def end_episode(self, outcome): ...

    def commit(self) -> ShardInfo: ...

    def abort(self) -> None: ...


class _FoundEpisode:
    def __init__(self, episode_id: str):
        self.episode_id = episode_id
        self.chunk_offsets: list[int] = []
        self.counts: dict[int, int] = {}
        self.broken = ""
        self.record: EpisodeRecord | None = None


def _scan_episodes(path: Path) -> tuple[dict | None, dict[str, int] | None, list[_FoundEpisode]]:
    """First pass: the stored schema and channel map, and the episodes whose end record is on disk with every
    chunk between their begin and end records intact."""
    stored_schema, channels = None, None
    ended: list[_FoundEpisode] = []
    current: _FoundEpisode | None = None
    with open(path, "rb") as f:
        for rec in RecordScan(f, os.fstat(f.fileno()).st_size, path.name):
            if rec.opcode == Opcode.DATA_END:
                break
            if rec.opcode == Opcode.CHUNK and current is not None:
                try:
                    for cid, *_ in iter_chunk_messages(chunk_bytes(parse_chunk(rec.body))):
                        current.counts[cid] = current.counts.get(cid, 0) + 1
                    current.chunk_offsets.append(rec.offset)
                except (CorruptShardError, McapError, struct.error, UnicodeDecodeError) as e:
                    current.broken = f"chunk at byte {rec.offset}: {e}"
            elif rec.opcode == Opcode.METADATA:
                try:
                    md = parse_metadata(rec.body)
                    if md.name == SHARD_META and stored_schema is None:
                        stored_schema = json.loads(md.metadata["frame_schema"])
                        channels = json.loads(md.metadata["channels"])
                    elif md.name == EPISODE_BEGIN_META:
                        current = _FoundEpisode(md.metadata["episode_id"])
                    elif md.name == EPISODE_ABORTED_META:
                        current = None
                    elif md.name == EPISODE_META and current is not None:
                        current.record = EpisodeRecord.from_dict(json.loads(md.metadata["record"]))
                        if not current.broken and current.record.meta.episode_id == current.episode_id:
                            ended.append(current)
                        current = None
                except (McapError, ValueError, KeyError, TypeError, struct.error, UnicodeDecodeError):
                    if current is not None:
                        current.broken = f"garbled metadata at byte {rec.offset}"
    return stored_schema, channels, ended


def _counts_match(ep: _FoundEpisode, plan: ChannelPlan, ids: dict[str, int]) -> bool:
    n = ep.record.num_frames
    for t in plan.topics:
        if t.view_only and t.topic not in ids:  # a view channel newer than the file
            continue
        c = ep.counts.get(ids.get(t.topic, -1), 0)
        if (c != n) if t.required else (c > n):
            return False
    return True


def _choose_schema(name: str, stored: dict | None, given: FrameSchema | None) -> FrameSchema:
    if stored is None:
        if given is None:
            raise CorruptShardError(f"{name}: no frame schema in the file and none given")
        return given
    schema = FrameSchema.from_dict(stored)
    if given is not None and given.to_dict() != schema.to_dict():
        raise SchemaError(f"{name} was written with a different frame schema than the one given")
    return schema


def salvage_into(path, make_writer: Callable[[FrameSchema], CopyingWriter],
                 schema: FrameSchema | None) -> ShardInfo | None:
    """Copy every complete episode of a truncated, temp or damaged MCAP file into `make_writer(schema)` and
    commit it.

    An episode is complete when its end record was written and every chunk it owns passes its CRC and holds
    all its frames' messages. Messages are copied as they are (images are not re-encoded); rows are
    renumbered from 0. The source file is only read. Returns None, writing nothing, when no episode is
    complete."""
    path = Path(path)
    if not path.is_file():
        raise DatasetNotFoundError(f"no MCAP file at {path}")
    stored, channels, ended = _scan_episodes(path)
    if not ended:
        return None
    schema = _choose_schema(path.name, stored, schema)
    plan = ChannelPlan(schema)
    # without the shard record, channel ids follow the plan's order (the writer registers them so)
    ids = channels or {t.topic: i + 1 for i, t in enumerate(plan.topics)}
    complete = [e for e in ended if _counts_match(e, plan, ids)]
    if not complete:
        return None
    topic_of = {cid: topic for topic, cid in ids.items()}
    writer = make_writer(schema)
    try:
        with open(path, "rb") as f:
            for ep in complete:
                writer.begin_episode(ep.record.meta)
                shift = writer.num_frames - ep.record.start_row
                for offset in ep.chunk_offsets:
                    length = struct.unpack("<Q", _read_exact(f, offset + 1, 8))[0]
                    data = chunk_bytes(parse_chunk(_read_exact(f, offset + 9, length)))
                    for cid, seq, log_time, payload in iter_chunk_messages(data):
                        if cid in topic_of:
                            writer.copy_message(topic_of[cid], log_time, seq + shift, payload)
                writer.end_episode(ep.record.outcome)
        return writer.commit()
    except BaseException:
        writer.abort()
        raise


def _read_exact(f, offset: int, n: int) -> bytes:
    f.seek(offset)
    data = f.read(n)
    if len(data) != n:
        raise CorruptShardError(f"{Path(f.name).name}: short read at byte {offset}")
    return data
