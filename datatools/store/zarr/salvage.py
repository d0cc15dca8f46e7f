"""Salvage of Zarr shards: every readable frame of a damaged or temp shard, copied into a fresh shard."""
from __future__ import annotations

from dataclasses import replace

from schemas import CorruptShardError, FrameSchema, SchemaError, UnknownVersionError

from ..base import EpisodeOutcome, EpisodeRecord, ShardInfo
from ..transfer import copy_episode
from .common import commit_salvaged
from .shard import shard_version_of
from .v1_reader import salvage_v1_shard
from .v2_reader import ZarrShardReaderV2
from .v2_writer import ZarrShardWriterV2


def salvage_zarr_shard(path, shards_dir, new_shard_id: str, schema: FrameSchema | None = None) -> ShardInfo | None:
    """Write every readable frame of a damaged or temp shard into a fresh committed shard (same version).

    v2 salvages at the granularity of the damage: an episode whose frames all read is copied whole; one with
    damaged frames is copied as its runs of intact frames. The first run keeps the episode id and, when it
    reaches the episode's end, its outcome; a run that does not end the episode is recorded with outcome
    "running" (its end is not known), a run that does not start it gets the id `<id>@<first frame>`.
    Nothing is filled in: a lost frame is absent, never zeros."""
    try:
        version = shard_version_of(path)
    except (CorruptShardError, UnknownVersionError):
        return None
    if version == 1:
        return salvage_v1_shard(path, shards_dir, new_shard_id, schema)
    try:
        reader = ZarrShardReaderV2(path, allow_incomplete=True)
    except (CorruptShardError, SchemaError, UnknownVersionError):
        return None
    if schema is not None and [f.to_dict() for f in schema] != [f.to_dict() for f in reader.schema]:
        raise SchemaError(f"{path}: shard fields differ from the dataset schema")
    bad, _ = reader.damaged_rows()
    writer = ZarrShardWriterV2(shards_dir, new_shard_id, reader.schema)

    def copy_intact_runs() -> None:
        for rec in reader.episodes:
            for sub in _intact_runs(rec, bad):
                try:
                    _copy_run(reader, rec, sub, writer)
                except CorruptShardError:
                    continue

    return commit_salvaged(writer, copy_intact_runs)


def _intact_runs(rec: EpisodeRecord, bad: dict[int, str]) -> list[tuple[int, int]]:
    """(first, stop) frame ranges of an episode whose rows are all intact."""
    runs, start = [], None
    for k in range(rec.num_frames + 1):
        ok = k < rec.num_frames and (rec.start_row + k) not in bad
        if ok and start is None:
            start = k
        elif not ok and start is not None:
            runs.append((start, k))
            start = None
    return runs


def _copy_run(reader, rec: EpisodeRecord, run: tuple[int, int], writer) -> None:
    a, b = run
    if (a, b) == (0, rec.num_frames):
        copy_episode(reader, rec, writer, reader.schema)
        return
    eid = rec.meta.episode_id if a == 0 else f"{rec.meta.episode_id}@{a}"
    extras = {**rec.outcome.extras, "salvaged_from": rec.meta.episode_id, "frames": [a, b]}
    outcome = replace(rec.outcome, extras=extras) if b == rec.num_frames else \
        EpisodeOutcome("running", rec.outcome.route_completion, rec.outcome.num_steps, extras=extras)
    sub = EpisodeRecord(replace(rec.meta, episode_id=eid), outcome, rec.start_row + a, b - a)

    def rename(cols: dict) -> dict:
        if "episode_id" in cols:
            cols["episode_id"] = [eid] * len(cols["episode_id"])
        return cols

    copy_episode(reader, sub, writer, reader.schema, transform=rename)
