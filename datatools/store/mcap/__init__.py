"""MCAP shards: one .mcap file per shard, zstd chunks with CRCs, Foxglove schemas (see channels).

File layout, in write order::

    header, schemas + channels (all registered up front)
    metadata drivekit.shard           shard version, FrameSchema, topic -> channel id
    per episode:
      metadata drivekit.episode_begin
      chunks of the episode's messages, /frame JSON records among them, in time order
                                        (a chunk never spans two episodes)
      attachment drivekit.frames/<id>   the episode's /frame records again, zstd JSON lines: readers of
                                        scalars take them from here without decompressing sensor chunks
      metadata drivekit.episode         EpisodeRecord: the episode is complete once this is on disk
      (or metadata drivekit.episode_aborted)
    metadata drivekit.episodes        the full episode list
    data end (data-section CRC), summary (chunk/message/metadata indexes), footer

Every message's MCAP ``sequence`` is its row (frame number within the shard) and the JSON record repeats it.
``log_time`` is wall-clock time: the episode's collection start (``EpisodeMeta.start_unix_ns``) plus ``t_ns``,
kept strictly increasing through the shard; an episode without a start time (synthetic data) starts one
second after the previous one ended. Messages are written in log-time order, so a viewer streaming the file
never goes back in time.

Modules, from the bottom up: scan (a tolerant record scan and the metadata names), channels (topics and
their messages), salvage (copies complete episodes into a writer it is given), writer, reader, layout (the
Foxglove layout of the topics).
"""
from .reader import McapShardReader, RowIndexError, open_mcap_shard
from .scan import EPISODE_META, EPISODES_META, SHARD_META
from .writer import McapShardWriter, ShardStateError, salvage_mcap_shard

__all__ = ["McapShardWriter", "McapShardReader", "open_mcap_shard", "salvage_mcap_shard", "ShardStateError",
           "RowIndexError", "SHARD_META", "EPISODE_META", "EPISODES_META"]
