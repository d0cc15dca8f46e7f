"""Zarr v3 shards: format version 2 (v2_layout, v2_writer, v2_reader) and version 1 (v1_writer, v1_reader).

shard.py picks the class by version; this package's face is what formats.FORMATS["zarr"] loads.
"""
from .common import ATTR_KEY
from .salvage import salvage_zarr_shard
from .shard import ZarrShardReader, ZarrShardWriter, open_zarr_shard, shard_version_of
from .v1_reader import ZarrShardReaderV1
from .v1_writer import ZarrShardWriterV1
from .v2_reader import ZarrShardReaderV2
from .v2_writer import ZarrShardWriterV2

__all__ = ["ATTR_KEY", "ZarrShardReader", "ZarrShardReaderV1", "ZarrShardReaderV2", "ZarrShardWriter",
           "ZarrShardWriterV1", "ZarrShardWriterV2", "open_zarr_shard",
           "salvage_zarr_shard", "shard_version_of"]
