"""Salvage of MCAP shards: copy every complete episode of a truncated, temp or damaged file into a new shard.

Two passes over the file with the tolerant record scan: the first finds the episodes whose end record is on
disk and whose chunks all pass their CRC, the second copies their messages as they are (no re-encoding)
into a fresh McapShardWriter, renumbering rows from 0.
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path

from mcap.exceptions import McapError
from mcap.opcode import Opcode

from schemas.errors import CorruptShardError, DatasetNotFoundError, SchemaError
from schemas.frame import FrameSchema
from .base import EpisodeRecord, ShardInfo
from .mcap_channels import ChannelPlan
from .mcap_scan import (EPISODE_ABORTED_META, EPISODE_BEGIN_META, EPISODE_META, SHARD_META, RecordScan, chunk_bytes,
                        iter_chunk_messages, parse_chunk, parse_metadata)


class _FoundEpisode:
    def __init__(self, episode_id: str):
        self.episode_id = episode_id
        self.chunk_offsets: list[int] = []
        self.counts: dict[int, int] = {}
        self.broken = ""
        self.record: EpisodeRecord | None = None


def _scan_complete_episodes(path: Path, plan_for) -> tuple[dict | None, dict[str, int] | None, list[_FoundEpisode]]:
    """First pass of salvage: which episodes have their end record and every chunk intact."""
    shard_meta, channels = None, None
    complete: list[_FoundEpisode] = []
    current: _FoundEpisode | None = None
    with open(path, "rb") as f:
        scan = RecordScan(f, os.fstat(f.fileno()).st_size, path.name)
        for rec in scan:
            if rec.opcode == Opcode.DATA_END:
                break
            if rec.opcode == Opcode.CHUNK:
                if current is None:
                    continue
                try:
                    data = chunk_bytes(parse_chunk(rec.body))
                    for cid, *_ in iter_chunk_messages(data):
                        current.counts[cid] = current.counts.get(cid, 0) + 1
                    current.chunk_offsets.append(rec.offset)
                except (CorruptShardError, McapError, struct.error, UnicodeDecodeError) as e:
                    current.broken = f"chunk at byte {rec.offset}: {e}"
                continue
            if rec.opcode != Opcode.METADATA:
                continue
            try:
                md = parse_metadata(rec.body)
                if md.name == SHARD_META and shard_meta is None:
                    shard_meta = json.loads(md.metadata["frame_schema"])
                    channels = json.loads(md.metadata["channels"])
                elif md.name == EPISODE_BEGIN_META:
                    current = _FoundEpisode(md.metadata["episode_id"])
                elif md.name == EPISODE_ABORTED_META:
                    current = None
                elif md.name == EPISODE_META and current is not None:
                    current.record = EpisodeRecord.from_dict(json.loads(md.metadata["record"]))
                    if not current.broken and current.record.meta.episode_id == current.episode_id:
                        complete.append(current)
                    current = None
            except (McapError, ValueError, KeyError, TypeError, struct.error, UnicodeDecodeError):
                if current is not None:
                    current.broken = f"garbled metadata at byte {rec.offset}"
    complete = [e for e in complete if _counts_match(e, plan_for(shard_meta), channels)]
    return shard_meta, channels, complete


def _counts_match(ep: _FoundEpisode, plan: ChannelPlan, channels: dict[str, int] | None) -> bool:
    ids = channels or {t.topic: i + 1 for i, t in enumerate(plan.topics)}
    n = ep.record.num_frames
    for t in plan.topics:
        c = ep.counts.get(ids.get(t.topic, -1), 0)
        if (c != n) if t.required else (c > n):
            return False
    return True


def salvage_mcap_shard(path, shards_dir: Path, new_shard_id: str, schema: FrameSchema | None) -> ShardInfo | None:
    """Copy every complete episode of a truncated, temp or damaged MCAP file into a new committed shard.

    An episode is complete when its end record was written and every chunk it owns passes its CRC. Messages
    are copied as they are (images are not re-encoded); rows are renumbered from 0. The source file is only
    read. Returns None when no complete episode is found (and writes nothing)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetNotFoundError(f"no MCAP file at {path}")
    chosen: dict[str, FrameSchema] = {}

    def plan_for(stored: dict | None) -> ChannelPlan:
        if "plan" not in chosen:
            if stored is not None:
                stored_schema = FrameSchema.from_dict(stored)
                if schema is not None and schema.to_dict() != stored_schema.to_dict():
                    raise SchemaError(f"{path.name} was written with a different frame schema than the one given")
                chosen["schema"] = stored_schema
            elif schema is not None:
                chosen["schema"] = schema
            else:
                raise CorruptShardError(f"{path.name}: no frame schema in the file and none given")
            chosen["plan"] = ChannelPlan(chosen["schema"])
        return chosen["plan"]

    shard_meta, channels, complete = _scan_complete_episodes(path, plan_for)
    if not complete:
        return None
    plan = plan_for(shard_meta)
    topic_of = {cid: t for t, cid in (channels or {t.topic: i + 1 for i, t in enumerate(plan.topics)}).items()}
    from .mcap_shard import McapShardWriter

    writer = McapShardWriter(Path(shards_dir), new_shard_id, chosen["schema"])
    try:
        with open(path, "rb") as f:
            for ep in complete:
                writer.begin_episode(ep.record.meta)
                shift = writer.num_frames - ep.record.start_row
                for offset in ep.chunk_offsets:
                    f.seek(offset + 9)
                    length = struct.unpack("<Q", _read_exact(f, offset + 1, 8))[0]
                    data = chunk_bytes(parse_chunk(_read_exact(f, offset + 9, length)))
                    for cid, seq, log_time, payload in iter_chunk_messages(data):
                        if cid in topic_of:
                            writer._copy_message(topic_of[cid], log_time, seq + shift, payload)
                writer.end_episode(ep.record.outcome)
        return writer.commit()
    except BaseException:
        writer.abort()
        raise


def _read_exact(f, offset: int, n: int) -> bytes:
    f.seek(offset)
    data = f.read(n)
    if len(data) != n:
        raise CorruptShardError(f"{getattr(f, 'name', 'file')}: short read at byte {offset}")
    return data
