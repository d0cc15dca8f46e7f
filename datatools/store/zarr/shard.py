"""The Zarr shard of a format version: writers and readers chosen by version, and the format's entry points.

A new shard is written as version 2 unless the dataset it joins is version 1 (`format_version=1`, so a v1
dataset stays one; `drivekit migrate` upgrades it); a shard is read by the class of the version its
attributes record.
"""
from __future__ import annotations

from pathlib import Path

from schemas import FrameSchema, UnknownVersionError

from .common import SHARD_VERSION_V2, group_meta
from .v1_reader import ZarrShardReaderV1
from .v1_writer import ZarrShardWriterV1
from .v2_reader import ZarrShardReaderV2
from .v2_writer import ZarrShardWriterV2


class ZarrShardWriter:
    """The Zarr shard writer of a format version: 2 (default) or 1 (to extend a dataset written as v1)."""

    def __new__(cls, shards_dir, shard_id: str, schema: FrameSchema, *, format_version: int = SHARD_VERSION_V2,
                **options):
        if format_version == 1:
            return ZarrShardWriterV1(shards_dir, shard_id, schema, **options)
        if format_version != SHARD_VERSION_V2:
            raise UnknownVersionError(f"zarr shard format version {format_version!r} is not known")
        return ZarrShardWriterV2(shards_dir, shard_id, schema, **options)


def ZarrShardReader(path, schema: FrameSchema | None = None, *, allow_incomplete: bool = False, **kw):
    """The reader for a shard of either version (v1: ZarrShardReaderV1)."""
    meta = group_meta(Path(path))
    if meta["shard_version"] == 1:
        return ZarrShardReaderV1(path, schema, allow_incomplete=allow_incomplete, **kw)
    return ZarrShardReaderV2(path, schema, allow_incomplete=allow_incomplete, meta=meta, **kw)


def open_zarr_shard(path, schema: FrameSchema | None = None):
    return ZarrShardReader(path, schema)


def shard_version_of(path) -> int:
    return int(group_meta(Path(path))["shard_version"])
