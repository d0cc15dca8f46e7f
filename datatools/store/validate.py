"""validate_dataset: everything that can be wrong with a dataset root, one line per problem."""
from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from schemas import MANIFEST_NAME, TMP_PREFIX, CorruptShardError, DrivekitError, SchemaError, UnknownVersionError

from .convert import INCOMPLETE_NAME, read_incomplete
from .formats import format_of, open_shard
from .identity import identity_mismatch
from .index import read_tables
from .location import DatasetLocation

VALUE_BLOCK_ROWS = 64
log = logging.getLogger(__name__)


@dataclass
class Finding:
    """One problem or warning: a stable code for scripts, the file it is about (relative to the root), the text."""

    code: str
    file: str | None
    message: str

    def __str__(self) -> str:
        return f"{self.file}: {self.message}" if self.file and not self.message.startswith(self.file) \
            else self.message


@dataclass
class ValidationReport:
    root: str
    problems: list[str] = field(default_factory=list)  # one line each, str() of `findings`' problems
    warnings: list[str] = field(default_factory=list)
    shards: int = 0
    episodes: int = 0
    frames: int = 0
    findings: list[Finding] = field(default_factory=list)
    warning_findings: list[Finding] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def problem(self, code: str, file: str | None, message: str) -> None:
        f = Finding(code, file, message)
        log.debug("problem %s: %s", code, f)
        self.findings.append(f)
        self.problems.append(str(f))

    def warning(self, code: str, file: str | None, message: str) -> None:
        f = Finding(code, file, message)
        self.warning_findings.append(f)
        self.warnings.append(str(f))

    def to_json(self) -> dict:
        return {"root": self.root, "ok": self.ok, "shards": self.shards, "episodes": self.episodes,
                "frames": self.frames, "problems": [vars(f) for f in self.findings],
                "warnings": [vars(f) for f in self.warning_findings]}

    def summary(self) -> str:
        state = "ok" if self.ok else f"{len(self.problems)} problem(s)"
        return f"{self.root}: {state} ({self.shards} shards, {self.episodes} episodes, {self.frames} frames)"


def _non_finite(reader, schema, shard: str) -> list[tuple[str, str]]:
    """Fields holding NaN or inf, with the first bad row (the writer refuses them; a bad copy may not)."""
    names = [f.name for f in schema if f.np_dtype is not None and f.np_dtype.kind == "f"]
    out = []
    bad_seen: set[str] = set()
    for start in range(0, reader.num_frames, VALUE_BLOCK_ROWS):
        rows = np.arange(start, min(start + VALUE_BLOCK_ROWS, reader.num_frames))
        vals = reader.read_fields([n for n in names if n not in bad_seen], rows)
        for n, v in vals.items():
            finite = np.isfinite(np.asarray(v).reshape(len(rows), -1)).all(axis=1)
            if not finite.all():
                bad_seen.add(n)
                out.append((shard, f"field {n!r} holds NaN/inf at row {int(rows[np.argmin(finite)])}"))
    return out


def validate_dataset(root, check_values: bool = True, cache_dir=None, on_shard=None) -> ValidationReport:
    """Schema and versions, every shard's verify() (all chunks, checksums), NaN/inf in float fields,
    episodes split across shards or duplicated, interrupted writes (temp shards), manifest counts, and
    whether index.parquet / episodes.parquet match the shards. `on_shard("validate", done, total)`, if given,
    after each shard."""
    loc = DatasetLocation(root, cache_dir)
    m = loc.read_manifest()  # missing dataset / unknown manifest version: raised, one line in the CLI
    schema = m.frame_schema
    rep = ValidationReport(loc.url)
    marker = read_incomplete(loc)
    if marker is not None:
        rep.problem("incomplete", INCOMPLETE_NAME,
                    f"an interrupted convert of {marker.get('src')}: not every shard was converted; continue it with "
                    f"`drivekit convert {marker.get('src')} {root} --to {marker.get('to')} --resume`")
    for name in loc.temp_shards():
        rep.problem("temp_shard", f"shards/{name}", "interrupted write (temp shard); run `drivekit repair`"
                    if loc.is_local else "interrupted write or upload (temp shard); `drivekit collect --resume` "
                    "removes it (repair works on local roots)")
    for name in loc.stray_entries():
        rep.warning("not_a_shard", f"shards/{name}", "not a shard; ignored")
    for name in loc.quarantined():
        rep.warning("quarantined", f"shards/.quarantine/{name}", "quarantined by repair (kept, not read)")
    if loc.is_local:
        for p in sorted(loc.local_root.glob(TMP_PREFIX + "*")):
            rep.problem("metadata_leftover", p.name, "leftover of an interrupted metadata write; run `drivekit repair`")

    where: dict[str, list[str]] = defaultdict(list)
    shard_frames: dict[str, int] = {}
    names = loc.committed_shards()
    for i, name in enumerate(names):
        if on_shard is not None:
            on_shard("validate", i, len(names))
        log.info("validating shards/%s (%d of %d)", name, i + 1, len(names))
        if format_of(name) != m.format:
            rep.warning("format_mismatch", f"shards/{name}", f"a {format_of(name)} shard in a {m.format} dataset")
        try:
            reader = open_shard(loc.shard_path(name), schema)
        except (CorruptShardError, SchemaError, UnknownVersionError) as e:
            rep.problem("shard_unreadable", f"shards/{name}", str(e).split(': ', 1)[-1])
            continue
        except DrivekitError as e:  # e.g. the format's module is not available
            rep.problem("shard_unreadable", f"shards/{name}", str(e))
            continue
        if (why := identity_mismatch(m, reader)) is not None:  # never counted as this dataset's
            reader.close()
            rep.problem("foreign_shard", f"shards/{name}", f"{why}; `drivekit repair` quarantines it")
            continue
        try:
            for p in reader.verify():
                rep.problem("shard_corrupt", f"shards/{name}", p[len(name):].lstrip(": ") if p.startswith(name) else p)
            if check_values:
                try:
                    for _, msg in _non_finite(reader, schema, name):
                        rep.problem("non_finite", f"shards/{name}", msg)
                except CorruptShardError:
                    pass  # already reported by verify()
            rep.shards += 1
            rep.frames += reader.num_frames
            shard_frames[name] = reader.num_frames
            for rec in reader.episodes:
                where[rec.meta.episode_id].append(name)
        finally:
            reader.close()
    if on_shard is not None:
        on_shard("validate", len(names), len(names))
    rep.episodes = sum(len(s) for s in where.values())  # episode records; duplicates are reported below
    for ep, shards in sorted(where.items()):
        if len(shards) > 1:
            kind = "split across" if len(set(shards)) > 1 else "duplicated in"
            rep.problem("episode_split" if len(set(shards)) > 1 else "episode_duplicated", None,
                        f"episode {ep!r} is {kind} shards {', '.join(sorted(set(shards)))}")

    counts = m.counts or {}
    for key, have in (("shards", rep.shards), ("episodes", rep.episodes), ("frames", rep.frames)):
        if counts.get(key) != have:
            rep.problem("counts_mismatch", MANIFEST_NAME, f"counts.{key} is {counts.get(key)} but the shards hold "
                        f"{have}; run `drivekit index ROOT --rebuild`")
    try:
        episodes, index = read_tables(loc)
    except (SchemaError, UnknownVersionError) as e:
        rep.problem("tables_unreadable", None, str(e))
        return rep
    if index is None or episodes is None:
        rep.problem("tables_missing", None, "index.parquet / episodes.parquet missing; run `drivekit index ROOT --rebuild`")
        return rep
    idx_counts = dict(zip(*np.unique(np.asarray(index["shard"].to_pylist(), dtype=object), return_counts=True))) \
        if index.num_rows else {}
    if {k: int(v) for k, v in idx_counts.items()} != shard_frames:
        rep.problem("index_mismatch", "index.parquet", "index.parquet does not match the shards (rows per shard differ); "
                    "run `drivekit index ROOT --rebuild`")
    if sorted(episodes["episode_id"].to_pylist()) != sorted(e for e, s in where.items() for _ in s):
        rep.problem("episodes_mismatch", "episodes.parquet",
                    "episodes.parquet does not match the shards' episodes; run `drivekit index ROOT --rebuild`")
    return rep
