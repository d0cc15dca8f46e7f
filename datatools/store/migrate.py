"""migrate_dataset: rewrite a format-v1 dataset as format v2, without loss.

Every episode is copied frame by frame through the shard readers and writers: JPEG/PNG bytes as stored
(never re-encoded), float16 features as float16, everything else exact, the episode records (ids, outcomes,
steps) as they were. Shards keep their names. The v2 tables and per-field statistics are built at the end,
and (by default) every field of every frame of the new dataset is compared with the old one.

With `out`, the v2 dataset is written there and the v1 root is left untouched. Without it, the root is
migrated in place: the v2 dataset is first built and checked in `ROOT/.migrate-v2/`; then the v1 shards move
to `ROOT/.migrate-v1-shards/`, the v2 shards, tables and manifest move in, and only then are the v1 shards
removed. Running migrate again after an interruption finishes (or rolls back) what was started.
"""
from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

from schemas import (EPISODES_NAME, INDEX_NAME, MANIFEST_NAME, MANIFEST_VERSION, SHARDS_DIR,
                     DrivekitError)

from .convert import _compare
from .writer import finalize_dataset
from .location import DatasetLocation
from .lock import root_lock
from .transfer import copy_episode, rewrite_shards

WORK_DIR = ".migrate-v2"
OLD_SHARDS = ".migrate-v1-shards"


@dataclass
class MigrateReport:
    src: str
    dst: str
    from_version: int
    shards: int = 0
    episodes: int = 0
    frames: int = 0
    checked: bool = False
    in_place: bool = False
    note: str = ""

    def summary(self) -> str:
        if self.note:
            return self.note
        check = ", every frame compared equal" if self.checked else ""
        where = f"{self.src} (in place)" if self.in_place else f"{self.src} -> {self.dst}"
        return (f"migrated {where} from format v{self.from_version} to v{MANIFEST_VERSION}: {self.shards} shards, "
                f"{self.episodes} episodes, {self.frames} frames{check}")


def _copy(s_loc: DatasetLocation, d_loc: DatasetLocation, check: bool, rep: MigrateReport) -> None:
    m = s_loc.read_manifest()
    schema = m.frame_schema
    d_loc.prepare_destination("migrate")
    d_loc.write_manifest(replace(m, version=MANIFEST_VERSION, counts={"episodes": 0, "frames": 0, "shards": 0},
                                 stats={k: v for k, v in m.stats.items() if k not in ("fields", "index")}))
    infos = rewrite_shards(s_loc, d_loc, schema, schema, m.format,
                           lambda reader, rec, writer: copy_episode(reader, rec, writer, schema))
    rep.shards = len(infos)
    rep.episodes = sum(len(i.episodes) for i in infos)
    rep.frames = sum(i.num_frames for i in infos)
    finalize_dataset(d_loc.url, stats=True)
    if check:
        _compare(s_loc, d_loc, schema, m.format)
        rep.checked = True


def migrate_dataset(root, out=None, check: bool = True) -> MigrateReport:
    """Migrate `root` to format v2 (into `out`, or in place), holding the write lock of the root written."""
    with root_lock(root if out is None else out, "migrate"):
        return _migrate(root, out, check)


def _migrate(root, out, check: bool) -> MigrateReport:
    s_loc = DatasetLocation(root)
    if out is None and s_loc.is_local:
        resumed = _resume_in_place(s_loc.local_root)
        if resumed is not None:
            return resumed
    m = s_loc.read_manifest()
    rep = MigrateReport(s_loc.url, str(out) if out is not None else s_loc.url, m.version, in_place=out is None)
    if m.version >= MANIFEST_VERSION:
        rep.note = f"{s_loc.url}: already format v{m.version}; nothing to migrate"
        return rep
    if out is not None:
        _copy(s_loc, DatasetLocation(out), check, rep)
        return rep
    if not s_loc.is_local:
        raise DrivekitError(f"{root}: in-place migration works on a local root; pass --out DST for a remote one")
    root = s_loc.local_root
    work = root / WORK_DIR
    if work.exists():
        shutil.rmtree(work)  # an earlier run stopped before its copy was complete: start it again
    _copy(s_loc, DatasetLocation(str(work)), check, rep)
    _swap_in(root)
    return rep


def _swap_in(root: Path) -> None:
    """Move the checked v2 copy in place of the v1 shards, then remove them (each step safe to redo)."""
    work = root / WORK_DIR
    old = root / OLD_SHARDS
    if not old.exists():
        os.rename(root / SHARDS_DIR, old)
    if (work / SHARDS_DIR).exists():
        os.rename(work / SHARDS_DIR, root / SHARDS_DIR)
    for name in (EPISODES_NAME, INDEX_NAME, MANIFEST_NAME):  # the manifest last: it says "v2"
        if (work / name).exists():
            os.replace(work / name, root / name)
    shutil.rmtree(old)
    shutil.rmtree(work)


def _resume_in_place(root: Path) -> MigrateReport | None:
    """Finish an in-place migration cut short after its v2 copy was complete; None when there is none."""
    work, old = root / WORK_DIR, root / OLD_SHARDS
    if not old.exists():
        return None
    done = (root / MANIFEST_NAME).exists() and DatasetLocation(str(root)).read_manifest().version >= MANIFEST_VERSION
    if done or (work / MANIFEST_NAME).exists():  # the swap had started: the checked copy is complete
        _swap_in(root)
        return MigrateReport(str(root), str(root), 1, in_place=True,
                             note=f"{root}: finished an interrupted in-place migration to format v{MANIFEST_VERSION}")
    if not (root / SHARDS_DIR).exists():  # nothing left to finish with: put the v1 shards back
        os.rename(old, root / SHARDS_DIR)
    return None
