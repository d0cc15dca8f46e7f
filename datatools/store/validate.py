"""validate_dataset: everything that can be wrong with a dataset root, one line per problem."""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from schemas import MANIFEST_NAME, TMP_PREFIX, CorruptShardError, DrivekitError, SchemaError, UnknownVersionError

from .formats import format_of, open_shard
from .index import read_tables
from .location import DatasetLocation
from .transfer import read_fields_any

VALUE_BLOCK_ROWS = 64


@dataclass
class ValidationReport:
    root: str
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    shards: int = 0
    episodes: int = 0
    frames: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        state = "ok" if self.ok else f"{len(self.problems)} problem(s)"
        return f"{self.root}: {state} ({self.shards} shards, {self.episodes} episodes, {self.frames} frames)"


def _non_finite(reader, schema, shard: str) -> list[str]:
    """Fields holding NaN or inf, with the first bad row (the writer refuses them; a bad copy may not)."""
    names = [f.name for f in schema if f.np_dtype is not None and f.np_dtype.kind == "f"]
    out = []
    bad_seen: set[str] = set()
    for start in range(0, reader.num_frames, VALUE_BLOCK_ROWS):
        rows = np.arange(start, min(start + VALUE_BLOCK_ROWS, reader.num_frames))
        vals = read_fields_any(reader, [n for n in names if n not in bad_seen], rows)
        for n, v in vals.items():
            finite = np.isfinite(np.asarray(v).reshape(len(rows), -1)).all(axis=1)
            if not finite.all():
                bad_seen.add(n)
                out.append(f"{shard}: field {n!r} holds NaN/inf at row {int(rows[np.argmin(finite)])}")
    return out


def validate_dataset(root, check_values: bool = True, cache_dir=None) -> ValidationReport:
    """Schema and versions, every shard's verify() (all chunks, checksums), NaN/inf in float fields,
    episodes split across shards or duplicated, interrupted writes (temp shards), manifest counts, and
    whether index.parquet / episodes.parquet match the shards."""
    loc = DatasetLocation(root, cache_dir)
    m = loc.read_manifest()  # missing dataset / unknown manifest version: raised, one line in the CLI
    schema = m.frame_schema
    rep = ValidationReport(loc.url)
    for name in loc.temp_shards():
        rep.problems.append(f"shards/{name}: interrupted write (temp shard); run `drivekit repair`")
    for name in loc.stray_entries():
        rep.warnings.append(f"shards/{name}: not a shard; ignored")
    for name in loc.quarantined():
        rep.warnings.append(f"shards/.quarantine/{name}: quarantined by repair (kept, not read)")
    if loc.is_local:
        for p in sorted(loc.local_root.glob(TMP_PREFIX + "*")):
            rep.problems.append(f"{p.name}: leftover of an interrupted metadata write; run `drivekit repair`")

    where: dict[str, list[str]] = defaultdict(list)
    shard_frames: dict[str, int] = {}
    for name in loc.committed_shards():
        if format_of(name) != m.format:
            rep.warnings.append(f"shards/{name}: a {format_of(name)} shard in a {m.format} dataset")
        try:
            reader = open_shard(loc.shard_path(name), schema)
        except (CorruptShardError, SchemaError, UnknownVersionError) as e:
            rep.problems.append(f"shards/{name}: {str(e).split(': ', 1)[-1]}")
            continue
        except DrivekitError as e:  # e.g. the format's module is not available
            rep.problems.append(f"shards/{name}: {e}")
            continue
        try:
            rep.problems += [p if p.startswith(name) else f"{name}: {p}" for p in reader.verify()]
            if check_values:
                try:
                    rep.problems += _non_finite(reader, schema, name)
                except CorruptShardError:
                    pass  # already reported by verify()
            rep.shards += 1
            rep.frames += reader.num_frames
            shard_frames[name] = reader.num_frames
            for rec in reader.episodes:
                where[rec.meta.episode_id].append(name)
        finally:
            reader.close()
    rep.episodes = sum(len(s) for s in where.values())  # episode records; duplicates are reported below
    for ep, shards in sorted(where.items()):
        if len(shards) > 1:
            kind = "split across" if len(set(shards)) > 1 else "duplicated in"
            rep.problems.append(f"episode {ep!r} is {kind} shards {', '.join(sorted(set(shards)))}")

    counts = m.counts or {}
    for key, have in (("shards", rep.shards), ("episodes", rep.episodes), ("frames", rep.frames)):
        if counts.get(key) != have:
            rep.problems.append(f"{MANIFEST_NAME}: counts.{key} is {counts.get(key)} but the shards hold {have}; "
                                "run `drivekit index ROOT --rebuild`")
    try:
        episodes, index = read_tables(loc)
    except (SchemaError, UnknownVersionError) as e:
        rep.problems.append(str(e))
        return rep
    if index is None or episodes is None:
        rep.problems.append("index.parquet / episodes.parquet missing; run `drivekit index ROOT --rebuild`")
        return rep
    idx_counts = dict(zip(*np.unique(np.asarray(index["shard"].to_pylist(), dtype=object), return_counts=True))) \
        if index.num_rows else {}
    if {k: int(v) for k, v in idx_counts.items()} != shard_frames:
        rep.problems.append("index.parquet does not match the shards (rows per shard differ); "
                            "run `drivekit index ROOT --rebuild`")
    if sorted(episodes["episode_id"].to_pylist()) != sorted(e for e, s in where.items() for _ in s):
        rep.problems.append("episodes.parquet does not match the shards' episodes; run `drivekit index ROOT --rebuild`")
    return rep
