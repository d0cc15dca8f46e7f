"""Where a dataset lives: a local folder or any fsspec URL (memory://, s3://, ...).

Shards are always written on local disk and committed there, then uploaded to a remote root so that a
reader listing it never takes a half-uploaded shard for a committed one. A file shard (MCAP) is uploaded
to `shards/.tmp-...` and moved to its final name (on an object store a server-side copy: the object
appears whole or not at all). A directory shard (Zarr) cannot be moved at once on an object store (no
directory rename: a move copies object by object), so it is uploaded under its final name with its
group's `zarr.json` last; on a remote root a Zarr shard counts as committed only once that object is
there, and one without it is an interrupted upload, listed with the temp shards (`collect --resume`
removes it). Listings of a remote root are never served from fsspec's listing cache: other processes
(collect workers) write there. Reading a remote shard downloads it once into a local cache (shard names
carry a uuid and committed shards never change, so the name is the cache key).
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import posixpath
import re
import shutil
import tempfile
import uuid
from pathlib import Path

import fsspec
import pyarrow as pa
import pyarrow.parquet as pq
from fsspec.implementations.local import LocalFileSystem

from schemas import (MANIFEST_NAME, SHARDS_DIR, TMP_PREFIX, DatasetManifest, DatasetNotFoundError, SchemaError,
                     atomic_write_bytes)
from schemas.errors import DrivekitError, short_reason
from schemas.manifest import read_manifest

from .formats import format_of, parse_shard_id, shard_id_of_tmp

QUARANTINE_DIR = ".quarantine"
# the object a directory shard on a remote root is uploaded last: committed once it is there
DIR_SHARD_MARKER = "zarr.json"


def default_cache_dir() -> Path:
    return Path(os.environ.get("DRIVEKIT_CACHE") or Path(tempfile.gettempdir()) / "drivekit-cache")


def _is_url(root: str) -> bool:
    """A URL with a scheme (`s3://...`, `memory://...`, `simplecache::s3://...`); anything else is a local path."""
    return bool(re.match(r"[A-Za-z][A-Za-z0-9+.\-]*(://|::)", root)) and "://" in root or root.startswith("file:")


class DatasetLocation:
    def __init__(self, root, cache_dir: str | os.PathLike | None = None):
        self.url = os.fspath(root)
        if _is_url(self.url):
            try:
                self.fs, self.path = fsspec.core.url_to_fs(self.url)
            except (ImportError, ValueError) as e:  # e.g. s3:// without s3fs, an unknown protocol
                raise DrivekitError(f"{self.url}: cannot open this URL ({short_reason(e)})") from None
        else:  # a local path is a local path: no fsspec URL chaining on `::`
            self.fs, self.path = LocalFileSystem(), os.path.abspath(self.url)
        self.is_local = isinstance(self.fs, LocalFileSystem)
        self.local_root = Path(self.path) if self.is_local else None
        key = hashlib.sha1(self.url.encode()).hexdigest()[:16]
        self.cache_dir = Path(cache_dir) if cache_dir else default_cache_dir() / key

    def __str__(self) -> str:
        return self.url

    def join(self, *parts: str) -> str:
        return posixpath.join(self.path, *parts)

    # ---------------------------------------------------------------- small files
    def _uncached(self) -> None:
        """Forget fsspec's cached listings of a remote root: other processes write there."""
        if not self.is_local:
            self.fs.invalidate_cache()

    def exists(self, rel: str) -> bool:
        self._uncached()
        return self.fs.exists(self.join(rel))

    def read_bytes(self, rel: str) -> bytes:
        return self.fs.cat_file(self.join(rel))

    def write_bytes(self, rel: str, data: bytes) -> None:
        if self.is_local:
            atomic_write_bytes(self.local_root / rel, data)
        else:  # object stores replace a whole object at once
            self.fs.pipe_file(self.join(rel), data)

    def read_manifest(self) -> DatasetManifest:
        if self.is_local:
            return read_manifest(self.local_root)
        self._uncached()
        if not self.fs.exists(self.path):
            raise DatasetNotFoundError(f"no dataset at {self.url}: path does not exist")
        if not self.exists(MANIFEST_NAME):
            raise DatasetNotFoundError(f"no dataset at {self.url}: {MANIFEST_NAME} not found")
        try:
            d = json.loads(self.read_bytes(MANIFEST_NAME))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise SchemaError(f"{self.url}/{MANIFEST_NAME}: not valid JSON ({e})") from None
        return DatasetManifest.from_dict(d, source=f"{self.url}/{MANIFEST_NAME}")

    def write_manifest(self, m: DatasetManifest) -> None:
        self.makedirs("")
        self.write_bytes(MANIFEST_NAME, m.to_json().encode())

    def create_manifest(self, m: DatasetManifest) -> bool:
        """Write the manifest of a new dataset unless one is there already: the writers of a new dataset
        (collect workers) start together, and only the first one's manifest (and dataset id) may stand.
        True when this one was written."""
        self.makedirs("")
        data = m.to_json().encode()
        if self.is_local:
            path = self.local_root / MANIFEST_NAME
            tmp = path.with_name(f"{TMP_PREFIX}{uuid.uuid4().hex}-{MANIFEST_NAME}")
            atomic_write_bytes(tmp, data)
            try:
                os.link(tmp, path)  # fails if the name exists: a create-if-absent of a whole file
                return True
            except FileExistsError:
                return False
            except OSError:  # a filesystem without hard links
                if path.exists():
                    return False
                os.replace(tmp, path)
                return True
            finally:
                tmp.unlink(missing_ok=True)
        try:
            self.fs.pipe_file(self.join(MANIFEST_NAME), data, mode="create")
            return True
        except FileExistsError:
            return False
        except (NotImplementedError, TypeError, ValueError):  # no exclusive create on this filesystem
            self.write_bytes(MANIFEST_NAME, data)
            return True

    def read_table(self, rel: str) -> pa.Table | None:
        if not self.exists(rel):
            return None
        # an Arrow buffer, not a Python file object, and no thread pool: the tables are small, and a read
        # through a Python file on Arrow's pools is what leaves native threads busy at interpreter exit
        try:
            return pq.read_table(pa.BufferReader(self.read_bytes(rel)), use_threads=False)
        except (pa.ArrowException, OSError) as e:  # zero bytes, truncated footer, garbage
            if isinstance(e, OSError) and not isinstance(e, pa.ArrowException) and e.errno is not None:
                raise  # a real I/O error (permission, disk): the CLI reports it as such
            raise SchemaError(f"{self.join(rel)}: unreadable table ({short_reason(e)}); "
                              f"run `drivekit index {self.url} --rebuild`") from None

    def write_table(self, rel: str, table: pa.Table) -> None:
        buf = io.BytesIO()
        pq.write_table(table, buf, compression="zstd")
        self.write_bytes(rel, buf.getvalue())

    def makedirs(self, rel: str) -> None:
        self.fs.makedirs(self.join(rel) if rel else self.path, exist_ok=True)

    # ---------------------------------------------------------------- shards

    def prepare_destination(self, verb: str, shown: str | None = None) -> None:
        """Make this root ready for a new dataset that `verb` (convert, migrate, featurize) writes: refused,
        naming it as `shown` (default: its url), when it already holds a dataset or shards; then shards/ made."""
        shown = self.url if shown is None else shown
        try:
            self.read_manifest()
        except DatasetNotFoundError:
            pass
        else:
            raise SchemaError(f"{shown}: already holds a dataset; {verb} into a new folder")
        if self.committed_shards() or self.temp_shards():
            raise SchemaError(f"{shown}: shards/ is not empty; {verb} into a new folder")
        self.makedirs(SHARDS_DIR)
    def _shard_entries(self) -> list[str]:
        return sorted(self._listing())

    def _listing(self) -> dict[str, bool]:
        """The entries of shards/, each with whether it is complete (False: a remote directory shard whose
        commit marker has not been uploaded yet; every local entry and every file counts as complete)."""
        d = self.join(SHARDS_DIR)
        self._uncached()
        if not self.fs.exists(d):
            return {}
        if self.is_local:
            return {posixpath.basename(p.rstrip("/")): True for p in self.fs.ls(d, detail=False)}
        out: dict[str, bool] = {}
        base = d.rstrip("/") + "/"
        for p in self.fs.find(d, withdirs=False, detail=False):  # one listing of every object below shards/
            rel = p[len(base):] if p.startswith(base) else posixpath.relpath(p, d)
            if not rel or rel == ".":
                continue
            top, _, rest = rel.partition("/")
            marked = not rest or rest == DIR_SHARD_MARKER
            out[top] = out.get(top, False) or marked or format_of(top) != "zarr"
        return out

    def committed_shards(self) -> list[str]:
        return [n for n, whole in sorted(self._listing().items()) if whole and not n.startswith(".") and format_of(n)]

    def temp_shards(self) -> list[str]:
        """Temp shards of interrupted writes, and on a remote root directory shards whose upload was cut short."""
        return [n for n, whole in sorted(self._listing().items())
                if n.startswith(TMP_PREFIX) or (not whole and not n.startswith(".") and format_of(n))]

    def discard_temp_shards(self, worker: int) -> list[str]:
        """Remove the temp shards of writer `worker`: a task retried after its process died (Ray reruns a task
        whose worker was killed) drives all of its episodes again, so its predecessor's partial shard would
        only duplicate them. Safe only under the root lock, where no live writer shares the index."""
        gone = []
        for n in self.temp_shards():
            sid = shard_id_of_tmp(n) or n  # (an interrupted upload already carries its final name)
            if sid and (p := parse_shard_id(sid)) and p[0] == worker:
                self.fs.rm(self.join(SHARDS_DIR, n), recursive=True)
                gone.append(n)
        return gone

    def quarantined(self) -> list[str]:
        d = self.join(SHARDS_DIR, QUARANTINE_DIR)
        self._uncached()
        if not self.fs.exists(d):
            return []
        return sorted(posixpath.basename(p.rstrip("/")) for p in self.fs.ls(d, detail=False))

    def stray_entries(self) -> list[str]:
        """Entries in shards/ that are neither shards, temp shards nor the quarantine folder."""
        return [n for n in self._shard_entries()
                if not n.startswith(TMP_PREFIX) and n != QUARANTINE_DIR and not format_of(n)]

    def shard_path(self, name: str) -> Path:
        """A local path to read a shard from: the file itself, or a cached download of a remote one."""
        if self.is_local:
            return self.local_root / SHARDS_DIR / name
        local = self.cache_dir / SHARDS_DIR / name
        if not local.exists():
            remote = self.join(SHARDS_DIR, name)
            self._uncached()
            if not self.fs.exists(remote):
                raise DatasetNotFoundError(f"{self.url}: shard {name} not found")
            part = local.parent / f"{TMP_PREFIX}{uuid.uuid4().hex}-{name}"
            part.parent.mkdir(parents=True, exist_ok=True)
            self.fs.get(remote, str(part), recursive=self.fs.isdir(remote))
            os.replace(part, local)
        return local

    def upload_shard(self, local: Path, name: str) -> None:
        """Upload a committed local shard so that it is never seen half-uploaded (see the module docstring):
        a file under a temp name, then moved to its final name; a directory under its final name, its
        commit marker last."""
        self.makedirs(SHARDS_DIR)
        final = self.join(SHARDS_DIR, name)
        if not local.is_dir():
            tmp = self.join(SHARDS_DIR, f"{TMP_PREFIX}{uuid.uuid4().hex}-{name}")
            self.fs.put_file(str(local), tmp)
            self.fs.mv(tmp, final)
            return
        marker = local / DIR_SHARD_MARKER
        if not marker.is_file():
            raise DrivekitError(f"{local}: a directory shard without {DIR_SHARD_MARKER}; not uploaded")
        files = sorted(p for p in local.rglob("*") if p.is_file() and p != marker)
        self.fs.put([str(p) for p in files], [posixpath.join(final, p.relative_to(local).as_posix()) for p in files])
        # the marker last, itself moved into place (whole on any filesystem, not only object stores)
        tmp = posixpath.join(final, f"{TMP_PREFIX}{uuid.uuid4().hex}-{DIR_SHARD_MARKER}")
        self.fs.put_file(str(marker), tmp)
        self.fs.mv(tmp, posixpath.join(final, DIR_SHARD_MARKER))


def remove_path(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()
