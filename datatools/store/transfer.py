"""Copying episodes between shards of any format (salvage, repair, convert, featurize)."""
from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from schemas import SHARDS_DIR, FrameSchema, FrameValueError

from .base import EpisodeRecord, ShardReader, ShardWriter
from .formats import FORMATS, open_shard
from .identity import dataset_identity

COPY_BLOCK_ROWS = 64


def read_block(reader: ShardReader, schema: FrameSchema, rows: np.ndarray) -> dict:
    """Every field for `rows`, image fields as their stored bytes (copied without re-encoding)."""
    return reader.read_fields(schema.names, rows, encoded=True)


def _refuse_non_finite(vals: dict, rec: EpisodeRecord, first_frame: int) -> None:
    for name, v in vals.items():
        if isinstance(v, np.ndarray) and v.dtype.kind == "f" and v.size:
            ok = np.isfinite(v.reshape(len(v), -1)).all(axis=1)
            if not ok.all():
                raise FrameValueError(f"field {name!r} holds NaN/inf in episode {rec.meta.episode_id!r} (frame "
                                      f"{first_frame + int(np.argmin(ok))}); such a value is refused in every "
                                      "format (`drivekit validate` lists them)")


def copy_episode(reader: ShardReader, rec: EpisodeRecord, writer: ShardWriter, schema: FrameSchema,
                 block: int = COPY_BLOCK_ROWS, transform: Callable[[dict], dict] | None = None,
                 on_block: Callable[[int], None] | None = None, finite: bool = False) -> None:
    """Copy one whole episode, `block` rows at a time; `transform(columns) -> columns` may rewrite each block
    (featurize: new teacher fields). `finite`: refuse NaN/inf in a float field (FrameValueError naming the
    field, the episode and the frame), as DatasetWriter refuses it at collection. On any error the writer
    drops the partial episode and it propagates."""
    writer.begin_episode(rec.meta)
    try:
        stop = rec.start_row + rec.num_frames
        for start in range(rec.start_row, stop, block):
            rows = np.arange(start, min(start + block, stop))
            vals = read_block(reader, schema, rows)
            if transform is not None:
                vals = transform(vals)
            if finite:
                _refuse_non_finite(vals, rec, rows[0] - rec.start_row)
            for i in range(len(rows)):
                writer.write_frame({k: v[i] for k, v in vals.items()})
            if on_block is not None:
                on_block(len(rows))
    except BaseException:
        writer.abort_episode()
        raise
    writer.end_episode(rec.outcome)


def rewrite_shards(s_loc, d_loc, src_schema: FrameSchema, dst_schema: FrameSchema, fmt: str,
                   per_episode: Callable, rename: Callable[[str], str] = lambda name: name,
                   on_shard: Callable[[int, int], None] | None = None, done: frozenset = frozenset()) -> list:
    """Every committed shard of `s_loc` read and written anew under `d_loc` (format `fmt`, `dst_schema`),
    episode by episode through `per_episode(reader, record, writer)`; each new shard commits atomically
    (staged locally for a remote root); `on_shard(done, total)` after each. Returns the new shards' ShardInfo,
    in order; a new id in `done` (already committed there) is skipped."""
    d_manifest = d_loc.read_manifest()
    options = {"format_version": d_manifest.version} if fmt == "zarr" else {}
    if options.get("format_version") != 1:  # the destination's id and schema hash (v1 shards carry none)
        options["identity"] = dataset_identity(d_manifest)
    staging = None if d_loc.is_local else Path(tempfile.mkdtemp(prefix="drivekit-rewrite-"))
    shards_dir = d_loc.local_root / SHARDS_DIR if d_loc.is_local else staging
    infos = []
    try:
        names = s_loc.committed_shards()
        for i, name in enumerate(names):
            new_id = rename(name)
            if new_id in done:  # committed by an earlier, interrupted run (convert --resume)
                if on_shard is not None:
                    on_shard(i + 1, len(names))
                continue
            with open_shard(s_loc.shard_path(name), src_schema) as reader:
                writer = FORMATS[fmt].writer(shards_dir, new_id, dst_schema, **options)
                try:
                    for rec in reader.episodes:
                        per_episode(reader, rec, writer)
                    infos.append(writer.commit())
                except BaseException:
                    writer.abort()
                    raise
            if staging is not None:
                d_loc.upload_shard(staging / new_id, new_id)
            logging.getLogger(__name__).info("wrote shards/%s from %s (%d of %d)", new_id, name, i + 1, len(names))
            if on_shard is not None:
                on_shard(i + 1, len(names))
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
    return infos
