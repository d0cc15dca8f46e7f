"""Shard writers and readers (Zarr v3, MCAP), the dataset writer, index, validation, repair, conversion."""
from .base import EncodedImage, EpisodeMeta, EpisodeOutcome, EpisodeRecord, ShardInfo, ShardReader, ShardWriter
from .writer import DatasetWriter, finalize_dataset
from .formats import FORMATS, format_available, format_of, new_shard_id, open_shard
from .index import QueryError, filter_table, parse_where, trim_mask
from .reader import DatasetReader, open_dataset, trimmed_index
from .zarr import ZarrShardReader, ZarrShardWriter, open_zarr_shard, salvage_zarr_shard
from .convert import ConvertReport, convert_dataset
from .migrate import MigrateReport, migrate_dataset
from .repair import RepairReport, repair_dataset
from .validate import ValidationReport, validate_dataset
