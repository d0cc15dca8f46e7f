"""Copying episodes between shards of any format (salvage, repair, convert)."""
from __future__ import annotations

import numpy as np

from schemas import FrameSchema

from .base import EpisodeRecord, ShardReader, ShardWriter

COPY_BLOCK_ROWS = 64
IMAGE_CODECS = ("jpeg", "png")


def read_fields_any(reader: ShardReader, names: list[str], rows: np.ndarray, **kw) -> dict:
    """{name: values} from any ShardReader: one batched call where the reader has one."""
    if hasattr(reader, "read_fields"):
        return reader.read_fields(names, rows, **kw)
    return {n: reader.read_field(n, rows) for n in names}


def read_block(reader: ShardReader, schema: FrameSchema, rows: np.ndarray) -> dict:
    """Every field for `rows`, image fields as their stored bytes when the reader can hand them out."""
    if hasattr(reader, "read_fields"):
        return reader.read_fields(schema.names, rows, encoded=True)
    encoded = getattr(reader, "read_encoded", None)
    return {spec.name: encoded(spec.name, rows) if encoded is not None and spec.codec in IMAGE_CODECS
            else reader.read_field(spec.name, rows) for spec in schema}


def copy_episode(reader: ShardReader, rec: EpisodeRecord, writer: ShardWriter, schema: FrameSchema,
                 block: int = COPY_BLOCK_ROWS) -> None:
    """Copy one whole episode; on any error the writer drops the partial episode and the error propagates."""
    writer.begin_episode(rec.meta)
    try:
        stop = rec.start_row + rec.num_frames
        for start in range(rec.start_row, stop, block):
            rows = np.arange(start, min(start + block, stop))
            vals = read_block(reader, schema, rows)
            for i in range(len(rows)):
                writer.write_frame({k: v[i] for k, v in vals.items()})
    except BaseException:
        writer.abort_episode()
        raise
    writer.end_episode(rec.outcome)
