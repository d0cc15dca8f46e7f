"""convert_dataset: zarr <-> mcap, shard by shard, without loss.

JPEG/PNG bytes are copied as stored (never re-encoded), float16 features stay float16 (a float16 value
read back as float32 and stored as float16 again is the same value), everything else is exact. Shard
ids keep their worker, sequence and uuid; only the suffix changes. `check=True` re-reads both datasets
and compares every field of every frame (images by their stored bytes).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np

from schemas import MANIFEST_VERSION, SHARDS_DIR, SchemaError

from .base import EncodedImage
from .writer import finalize_dataset
from .identity import new_dataset_id
from .formats import FORMATS, SUFFIXES, format_available, format_of, open_shard
from .location import DatasetLocation, remove_path
from .transfer import COPY_BLOCK_ROWS, copy_episode, read_block, rewrite_shards
from .lock import holds_root_lock


INCOMPLETE_NAME = "convert-incomplete.json"  # in a convert's destination until it has finished


@dataclass
class ConvertReport:
    src: str
    dst: str
    to: str
    shards: int = 0
    episodes: int = 0
    frames: int = 0
    checked: bool = False

    def summary(self) -> str:
        check = ", every frame compared equal" if self.checked else ""
        return (f"converted {self.src} -> {self.dst} ({self.to}): {self.shards} shards, {self.episodes} episodes, "
                f"{self.frames} frames{check}")


def _converted_id(name: str, to: str) -> str:
    fmt = format_of(name)
    return name[: -len(SUFFIXES[fmt])] + SUFFIXES[to]


def read_incomplete(loc: DatasetLocation) -> dict | None:
    """The marker an unfinished convert leaves in its destination ({"src", "to"}), or None."""
    if not loc.exists(INCOMPLETE_NAME):
        return None
    try:
        return json.loads(loc.read_bytes(INCOMPLETE_NAME))
    except ValueError:
        return {"src": "?", "to": "?"}


@holds_root_lock("convert", "dst")
def convert_dataset(src, dst, to: str, check: bool = False, on_shard=None, resume: bool = False) -> ConvertReport:
    """`on_shard(stage, done, total)`, if given, after each shard ("convert", then "check").

    Until it has finished, the destination holds INCOMPLETE_NAME (validate reports it); `resume=True`
    continues an interrupted convert into the same destination, keeping the shards it had committed."""
    if to not in FORMATS or not format_available(to):
        have = ", ".join(f for f in FORMATS if format_available(f))
        raise SchemaError(f"cannot convert to {to!r}; available: {have}")
    s_loc, d_loc = DatasetLocation(src), DatasetLocation(dst)
    m = s_loc.read_manifest()
    schema = m.frame_schema
    marker = read_incomplete(d_loc)
    done: frozenset = frozenset()
    if marker is not None and resume:
        if marker.get("src") != s_loc.url or marker.get("to") != to:
            raise SchemaError(f"{dst}: holds an interrupted convert of {marker.get('src')} to {marker.get('to')}, "
                              f"not of {s_loc.url} to {to}")
        if d_loc.is_local:  # the shard being written when it stopped is written again
            for name in d_loc.temp_shards():
                remove_path(d_loc.local_root / SHARDS_DIR / name)
        done = frozenset(d_loc.committed_shards())
    else:
        if marker is not None:
            raise SchemaError(f"{dst}: holds an interrupted convert of {marker.get('src')}; continue it with "
                              f"`drivekit convert {marker.get('src')} {dst} --to {marker.get('to')} --resume`")
        d_loc.prepare_destination("convert", shown=dst)
        d_loc.write_bytes(INCOMPLETE_NAME, json.dumps({"src": s_loc.url, "to": to}).encode())
        d_loc.write_manifest(replace(m, format=to, counts={"episodes": 0, "frames": 0, "shards": 0},
                                     version=MANIFEST_VERSION, stats={}, dataset_id=new_dataset_id()))
    rep = ConvertReport(s_loc.url, d_loc.url, to)
    rewrite_shards(s_loc, d_loc, schema, schema, to,
                   lambda reader, rec, writer: copy_episode(reader, rec, writer, schema, finite=True),
                   rename=lambda name: _converted_id(name, to),
                   on_shard=(lambda d, t: on_shard("convert", d, t)) if on_shard else None, done=done)
    counts = finalize_dataset(d_loc.url).counts
    rep.shards, rep.episodes, rep.frames = counts["shards"], counts["episodes"], counts["frames"]
    if d_loc.is_local:
        (d_loc.local_root / INCOMPLETE_NAME).unlink()
    else:
        d_loc.fs.rm(d_loc.join(INCOMPLETE_NAME))
    if check:
        _compare(s_loc, d_loc, schema, to, on_shard)
        rep.checked = True
    return rep


def _same(a, b) -> bool:
    if isinstance(a, (str, EncodedImage)):
        return a == b
    return np.array_equal(np.asarray(a), np.asarray(b))


def _compare(s_loc: DatasetLocation, d_loc: DatasetLocation, schema, to: str, on_shard=None) -> None:
    names = s_loc.committed_shards()
    for i, name in enumerate(names):
        if on_shard is not None:
            on_shard("check", i, len(names))
        with open_shard(s_loc.shard_path(name), schema) as a, \
                open_shard(d_loc.shard_path(_converted_id(name, to)), schema) as b:
            if [r.to_dict() for r in a.episodes] != [r.to_dict() for r in b.episodes] or a.num_frames != b.num_frames:
                raise SchemaError(f"conversion check: episodes of {name} differ after conversion")
            for start in range(0, a.num_frames, COPY_BLOCK_ROWS):
                rows = np.arange(start, min(start + COPY_BLOCK_ROWS, a.num_frames))
                va, vb = read_block(a, schema, rows), read_block(b, schema, rows)
                for f in schema.names:
                    if not all(_same(x, y) for x, y in zip(va[f], vb[f])):
                        raise SchemaError(f"conversion check: field {f!r} of {name} rows {rows[0]}-{rows[-1]} differs")
