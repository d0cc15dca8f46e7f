"""repair_dataset: recover every complete episode from interrupted and damaged shards, then rebuild the index.

- a temp shard (`shards/.tmp-*`, a writer killed before commit): its complete episodes are salvaged into a
  fresh committed shard; what remains (the unfinished episode's frames) moves to `shards/.quarantine/`,
  and a temp shard that holds nothing at all is removed;
- a committed shard that fails verify(): its readable episodes are salvaged, the original moves to
  `shards/.quarantine/` (never deleted: it may hold data salvage could not read);
- then index.parquet, episodes.parquet and the manifest counts are rebuilt.
A salvaged shard's id is derived from the original's name, so a repair interrupted half-way and run again
finds its earlier work instead of salvaging twice.
"""
from __future__ import annotations

import hashlib
import logging
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from schemas import SHARDS_DIR, TMP_PREFIX, CorruptShardError, DrivekitError, SchemaError, UnknownVersionError

from schemas.errors import disk_full, is_disk_full

from .writer import finalize_dataset
from .formats import FORMATS, format_of, new_shard_id, open_shard, parse_shard_id, shard_id_of_tmp
from .identity import identity_mismatch
from .location import QUARANTINE_DIR, DatasetLocation, remove_path
from .lock import holds_root_lock
from .zarr import ZarrShardReader

log = logging.getLogger(__name__)


@dataclass
class RepairReport:
    root: str
    actions: list[str] = field(default_factory=list)
    salvaged_episodes: int = 0
    quarantined: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    # one entry per salvaged shard: {"from": shards/NAME, "into": shards/NEW, "episodes": [ids], "frames": n}
    salvaged: list[dict] = field(default_factory=list)
    quarantine_reasons: dict[str, str] = field(default_factory=dict)

    def summary(self) -> str:
        if not (self.salvaged_episodes or self.quarantined or self.removed):
            return f"{self.root}: nothing to repair (tables rebuilt)"
        return (f"{self.root}: salvaged {self.salvaged_episodes} episode(s), quarantined {len(self.quarantined)}, "
                f"removed {len(self.removed)} empty leftover(s)")


def _salvage_id(name: str, fmt: str) -> str:
    parsed = parse_shard_id(shard_id_of_tmp(name) or name)
    worker, seq = parsed if parsed else (99, zlib.crc32(name.encode()) % 1_000_000)
    return new_shard_id(worker, seq, fmt, uid=hashlib.sha1(name.encode()).hexdigest()[:8])


def _recorded_episodes(path: Path, fmt: str) -> int | None:
    """How many complete episodes an uncommitted shard says it holds; None when it cannot tell."""
    if fmt == "zarr":
        try:
            return len(ZarrShardReader(path, allow_incomplete=True).episodes)
        except (CorruptShardError, SchemaError, UnknownVersionError):
            return None
    return None


def _holds_frames(path: Path, fmt: str) -> bool:
    """Whether a temp shard holds any frame data (a zarr chunk, or an mcap file past its header)."""
    if fmt == "zarr" and path.is_dir():
        return any(any(files for _, _, files in os.walk(field_dir / "c")) for field_dir in path.iterdir())
    return path.exists() and (path.is_dir() or path.stat().st_size > 4096)


@holds_root_lock("repair")
def repair_dataset(root, on_shard=None) -> RepairReport:
    """`on_shard("repair", done, total)`, if given, after each shard checked. A full disk stops it saying
    what it had done: salvage writes a new shard before an original moves, so no original is ever lost."""
    rep = RepairReport(str(root))
    try:
        return _repair(root, on_shard, rep)
    except BaseException as e:
        if not is_disk_full(e):
            raise
        raise disk_full("repair", e, f"it had salvaged {rep.salvaged_episodes} episode(s) into "
                        f"{len(rep.salvaged)} new shard(s) and quarantined {len(rep.quarantined)}; every original "
                        "shard is still under shards/ or shards/.quarantine/ (the partial salvage was discarded, "
                        "the tables were not rebuilt)") from None


def _repair(root, on_shard, rep: RepairReport) -> RepairReport:
    loc = DatasetLocation(root)
    if not loc.is_local:
        raise DrivekitError(f"{root}: repair works on a local dataset root (copy it locally first)")
    m = loc.read_manifest()
    schema = m.frame_schema
    shards_dir = loc.local_root / SHARDS_DIR
    quarantine = shards_dir / QUARANTINE_DIR
    rep.root = loc.url

    def move_aside(p: Path, why: str) -> None:
        quarantine.mkdir(parents=True, exist_ok=True)
        dst = quarantine / p.name
        if dst.exists():
            dst = quarantine / f"{p.name}.{hashlib.sha1(str(os.stat(p).st_mtime_ns).encode()).hexdigest()[:6]}"
        os.replace(p, dst)
        rep.quarantined.append(p.name)
        rep.quarantine_reasons[p.name] = why
        rep.actions.append(f"quarantined shards/{p.name}: {why}")
        log.info("%s", rep.actions[-1])

    def salvage(p: Path, fmt: str) -> int:
        """Salvage into a derived id; returns the number of episodes now safe in the salvaged shard."""
        new_id = _salvage_id(p.name, fmt)
        if (shards_dir / new_id).exists():  # an earlier, interrupted repair already did it
            with open_shard(shards_dir / new_id, schema) as r:
                return len(r.episodes)
        info = FORMATS[fmt].salvage(p, shards_dir, new_id, schema)
        if info is None:
            return 0
        rep.salvaged_episodes += len(info.episodes)
        rep.salvaged.append({"from": f"shards/{p.name}", "into": f"shards/{new_id}", "frames": info.num_frames,
                             "episodes": [e.meta.episode_id for e in info.episodes]})
        rep.actions.append(f"salvaged {len(info.episodes)} episode(s), {info.num_frames} frames, "
                           f"from shards/{p.name} into shards/{new_id}")
        log.info("%s", rep.actions[-1])
        return len(info.episodes)

    for name in loc.temp_shards():
        p = shards_dir / name
        fmt = format_of(shard_id_of_tmp(name) or name)
        if fmt is None:
            move_aside(p, "temp entry of unknown format")
            continue
        recorded = _recorded_episodes(p, fmt)
        saved = salvage(p, fmt)
        if recorded is not None and saved >= recorded and not _unfinished_frames(p, fmt):
            remove_path(p)
            rep.removed.append(name)
            rep.actions.append(f"removed shards/{name}: interrupted write, every complete episode salvaged")
        elif saved == 0 and not _holds_frames(p, fmt):
            remove_path(p)
            rep.removed.append(name)
            rep.actions.append(f"removed shards/{name}: empty leftover of an interrupted write")
        else:
            move_aside(p, "interrupted write; holds frames of an unfinished or unreadable episode")

    names = loc.committed_shards()
    for i, name in enumerate(names):
        if on_shard is not None:
            on_shard("repair", i, len(names))
        p = shards_dir / name
        why = None
        try:
            with open_shard(p, schema) as r:
                why = identity_mismatch(m, r)  # (checked first: a damaged foreign shard is not salvaged either)
                problems = [] if why else r.verify()
        except (CorruptShardError, UnknownVersionError) as e:
            problems = [str(e)]
        except SchemaError as e:  # another dataset's shard: quarantined whole, never adopted
            move_aside(p, f"not this dataset's frame schema ({str(e).split(': ', 1)[-1]})")
            continue
        if why is not None:  # another dataset's shard (its id or schema hash): quarantined whole, never adopted
            move_aside(p, f"not this dataset's shard: it {why}")
            continue
        if not problems:
            continue
        salvage(p, format_of(name))
        move_aside(p, problems[0].split(": ", 1)[-1])

    for p in sorted(loc.local_root.glob(TMP_PREFIX + "*")):  # atomic metadata writes cut short
        remove_path(p)
        rep.removed.append(p.name)
        rep.actions.append(f"removed {p.name}: leftover of an interrupted metadata write")

    if on_shard is not None:
        on_shard("repair", len(names), len(names))
    finalize_dataset(loc.url, on_shard=on_shard)
    rep.actions.append("rebuilt index.parquet, episodes.parquet and the manifest counts")
    return rep


def _unfinished_frames(p: Path, fmt: str) -> bool:
    """Whether a temp shard holds frames past its last complete episode (an episode cut short)."""
    if fmt != "zarr":
        return True  # cannot tell: keep it
    return ZarrShardReader(p, allow_incomplete=True).holds_unfinished_frames()
