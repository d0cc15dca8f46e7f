"""Zarr shards, format version 2: the reader (see v2_layout for the layout).

The reader parses the group's zarr.json once, caches each outer chunk's index, and reads and decodes exactly
the inner chunks asked for (pread + zstd + crc32c), without zarr's event loop; `damaged_rows` finds damage
frame by frame, which is what salvage copies around.
"""
from __future__ import annotations

import functools
import math
import os
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
import zarr

from schemas import CorruptShardError, FrameSchema, SchemaError, UnknownVersionError

from ..base import IMAGE_CODECS, EncodedImage, EpisodeRecord
from ..images import decode_image
from ..values import alloc_output, check_field_list, consecutive, copy_into
from .common import CACHE_BYTES_PER_FIELD, SHARD_VERSION_V2, ReaderCommon, dir_nbytes, group_meta, read_json
from .v2_layout import BIG_FRAME_BYTES, EMPTY, V2_BLOCK_ROWS, ArrayPlan, chunk_key, decode_inner, parse_index

MAX_OPEN_FILES = 256  # outer chunk files the readers of a process keep open (see _OpenFiles)


class ZarrShardReaderV2(ReaderCommon):
    """Reads a committed v2 shard (or, for salvage, the complete episodes of a temp one)."""

    ITER_BLOCK = 64  # iter_frames reads 64 frames at a time, whatever the shard's block_rows

    def __init__(self, path, schema: FrameSchema | None = None, *, allow_incomplete: bool = False,
                 cache_bytes_per_field: int = CACHE_BYTES_PER_FIELD, meta: dict | None = None):
        p = Path(path)
        self.path = str(p)
        self.meta = meta if meta is not None else group_meta(p)
        if self.meta.get("shard_version") != SHARD_VERSION_V2:
            raise UnknownVersionError(f"{p}: not a v2 shard")
        self.complete = bool(self.meta.get("complete"))
        if not self.complete and not allow_incomplete:
            raise CorruptShardError(f"{p}: shard was never committed (writer interrupted); run `drivekit repair`")
        try:
            stored = FrameSchema.from_dict(self.meta["schema"])
            check_field_list(self.meta["schema"], stored, str(p))
            self.plans = {n: ArrayPlan.from_dict(n, d) for n, d in self.meta["arrays"].items()}
            self.episodes = [EpisodeRecord.from_dict(d) for d in self.meta["episodes"]]
            self._num_frames = int(self.meta["num_frames"])
            self.categories = {k: list(v) for k, v in self.meta.get("categories", {}).items()}
        except (KeyError, TypeError, ValueError) as e:
            raise CorruptShardError(f"{p}: shard attributes damaged ({type(e).__name__}: {e})") from None
        if schema is not None and [f.to_dict() for f in schema] != [f.to_dict() for f in stored]:
            raise SchemaError(f"{p}: shard fields differ from the dataset schema")
        self.schema = stored
        self._arrays_of: dict[str, list[str]] = {}
        for n, pl in self.plans.items():
            self._arrays_of.setdefault(pl.field, []).append(n)
        missing = [f for f in stored.names if f not in self._arrays_of]
        if missing:
            raise CorruptShardError(f"{p}: no arrays for fields {', '.join(missing)}")
        self._index: dict[tuple[str, int], np.ndarray] = {}
        self._entries: dict[tuple[str, int], list] = {}  # the index as Python ints, for one-row reads
        self._cache: dict[str, OrderedDict] = {}
        self._cached_bytes: dict[str, int] = {}
        self._cache_bytes = cache_bytes_per_field
        self._group: zarr.Group | None = None  # opened by array(), for outside-reader access only

    @property
    def block_rows(self) -> int:
        return int(self.meta.get("block_rows", V2_BLOCK_ROWS))

    @property
    def stats(self) -> dict | None:
        return self.meta.get("stats")

    def chunk_rows(self, name: str) -> int:
        """Frames per inner chunk (the unit a read decodes): one."""
        return 1

    def array(self, name: str) -> zarr.Array:
        """The zarr-python array of a field (read-only; for images: the slots, see `<field>.length`)."""
        if name not in self.plans:
            raise SchemaError(f"shard has no array {name!r}")
        try:
            if self._group is None:
                self._group = zarr.open_group(zarr.storage.LocalStore(self.path, read_only=True), mode="r")
            return self._group[name]
        except Exception as e:
            raise CorruptShardError(f"{self.path}: array {name!r} unreadable ({type(e).__name__}: {e})") from None

    def field_nbytes(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for n, pl in self.plans.items():
            out[pl.field] = out.get(pl.field, 0) + dir_nbytes(Path(self.path) / n)
        return out

    # ---------------------------------------------------------------- inner chunks
    def _outer_index(self, name: str, outer: int) -> np.ndarray:
        key = (name, outer)
        idx = self._index.get(key)
        if idx is None:
            plan = self.plans[name]
            path = Path(self.path) / name / chunk_key(plan, outer)
            n_inner = plan.outer_rows
            with open(path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                tail = 16 * n_inner + 4
                if size < tail:
                    raise ValueError("outer chunk file truncated")
                idx = parse_index(os.pread(f.fileno(), tail, size - tail), n_inner, size)
            self._index[key] = idx
        return idx

    def _close_files(self, name: str | None = None) -> None:
        _OPEN_FILES.close(self.path, name)

    def _read_rows(self, name: str, rows) -> list[np.ndarray]:
        """Decoded values of one array at `rows` (sorted unique), each raising CorruptShardError on damage.

        The per-row cost is what a uniform random read pays for every array of a sample, so this works on
        Python ints and kept file descriptors (no Path objects, no numpy bookkeeping per row)."""
        plan = self.plans[name]
        R = plan.outer_rows
        rows = [int(r) for r in rows]
        out = []
        k = 0
        while k < len(rows):
            o = rows[k] // R
            j = k
            while j < len(rows) and rows[j] // R == o:
                j += 1
            sel = rows[k:j]
            key = (self.path, name, o)
            try:
                ent = self._entries.get((name, o))
                if ent is None:
                    ent = self._entries[(name, o)] = self._outer_index(name, o).tolist()
                ent = [ent[r - o * R] for r in sel]
                for r, (off, _) in zip(sel, ent):
                    if off == EMPTY:
                        raise CorruptShardError(f"{self.path}: field {plan.field!r} frame {r} missing "
                                                f"(array {name!r}: inner chunk not stored)")
                fd = _OPEN_FILES.acquire(key, os.path.join(self.path, name, chunk_key(plan, o)))
                try:
                    blobs = [os.pread(fd, ent[0][1], ent[0][0])] if len(sel) == 1 else _read_ranges(fd, ent)
                finally:
                    _OPEN_FILES.release(key)
            except (OSError, ValueError) as e:
                raise CorruptShardError(f"{self.path}: field {plan.field!r} frames {sel[0]}-{sel[-1]} "
                                        f"unreadable (array {name!r}, outer chunk {o}: {_why(e)})") from None
            for r, data in zip(sel, blobs):
                try:
                    out.append(decode_inner(plan, data))
                except Exception as e:
                    raise CorruptShardError(f"{self.path}: field {plan.field!r} frame {r} unreadable "
                                            f"(array {name!r}: {_why(e)})") from None
            k = j
        return out

    def _load(self, names, rows) -> None:
        """Decode the inner chunks of `rows` of every array of `names` not yet cached."""
        rows = sorted({int(r) for r in rows})
        for field in names:
            for a in self._arrays_of[field]:
                cache = self._cache.get(a)
                if cache is None:
                    cache = self._cache[a] = OrderedDict()
                need = [r for r in rows if r not in cache]
                if need:
                    added = 0
                    for r, v in zip(need, self._read_rows(a, need)):
                        cache[r] = v
                        added += v.nbytes
                    self._cached_bytes[a] = self._cached_bytes.get(a, 0) + added

    def chunk_tasks(self, names, rows) -> list:
        """One callable that decodes what `rows` need (DatasetReader.read_fields runs them across shards)."""
        rows = self._rows(rows)
        names = list(names)
        rows = rows.tolist()
        if all(r in self._cache.get(a, ()) for f in names for a in self._arrays_of[f] for r in rows):
            return []
        return [functools.partial(self._load, names, rows)]

    def _evict(self, name: str) -> None:
        cache = self._cache.get(name)
        if not cache:
            return
        total = self._cached_bytes.get(name, 0)  # kept up to date by _load: no walk over the cache per read
        while len(cache) > 1 and total > self._cache_bytes:
            _, old = cache.popitem(last=False)
            total -= old.nbytes
        self._cached_bytes[name] = total

    def read_fields(self, names, rows=None, *, encoded: bool = False, out: dict | None = None,
                    out_pos: np.ndarray | None = None) -> dict:
        """Values of several fields for `rows` (see ZarrShardReader v1: same contract)."""
        names = list(names)
        for n in names:
            if n not in self.schema:
                raise SchemaError(f"shard has no field {n!r}")
        rows = self._rows(rows)
        self._load(names, rows)
        if out is None:
            out = {n: alloc_output(self.schema[n], len(rows), encoded) for n in names}
            out_pos = np.arange(len(rows))
        for name in names:
            spec = self.schema[name]
            arrays = self._arrays_of[name]
            caches = [self._cache[a] for a in arrays]
            dst = out[name]
            if spec.codec in IMAGE_CODECS:
                for p, r in zip(out_pos, rows):
                    slot, n = caches[0][int(r)], int(caches[1][int(r)])
                    if not 0 <= n <= slot.size:
                        raise CorruptShardError(f"{self.path}: field {name!r} frame {int(r)}: image length {n} "
                                                f"outside its {slot.size}-byte slot")
                    data = slot[:n].tobytes()
                    if encoded:
                        dst[p] = EncodedImage(data, spec.codec)
                        continue
                    try:
                        decode_image(data, spec.shape, out=dst[p])
                    except CorruptShardError as e:
                        raise CorruptShardError(f"{self.path}: field {name!r}: {e}") from None
            elif spec.dtype == "str":
                cats = self.categories.get(name, [])
                for p, r in zip(out_pos, rows):
                    c = int(caches[0][int(r)])
                    if not 0 <= c < len(cats):
                        raise CorruptShardError(f"{self.path}: field {name!r} frame {int(r)}: code {c} has no "
                                                "category")
                    dst[p] = cats[c]
            elif len(rows) == 1 or math.prod(spec.shape) * dst.itemsize >= BIG_FRAME_BYTES:
                # one frame, or big frames: each straight from the cache into its place (stacking first
                # would copy every big frame twice)
                cache = caches[0]
                for p, r in zip(out_pos, rows):
                    copy_into(dst, slice(int(p), int(p) + 1), cache[int(r)][None])
            else:
                cache = caches[0]
                vals = np.stack([cache[int(r)] for r in rows]) if len(rows) else np.zeros((0,) + spec.shape)
                pos = out_pos
                if len(pos) and consecutive(np.asarray(pos)):
                    pos = slice(int(pos[0]), int(pos[-1]) + 1)
                copy_into(dst, pos, vals)
            for a in arrays:
                self._evict(a)
        return out

    # ---------------------------------------------------------------- checks
    def damaged_rows(self) -> tuple[dict[int, str], list[str]]:
        """({row: why} for every frame with an inner chunk that is missing or does not decode, other problems).

        Every inner chunk of every row < num_frames is read and checked (crc32c, decode, image length)."""
        n = self._num_frames
        bad: dict[int, str] = {}
        other: list[str] = []
        for name, plan in self.plans.items():
            adir = Path(self.path) / name
            if not (adir / "zarr.json").is_file():
                other.append(f"array {name!r} has no zarr.json")
                for r in range(n):
                    bad.setdefault(r, f"array {name!r} missing")
                continue
            if self.complete:
                try:
                    shape = read_json(adir / "zarr.json").get("shape")
                except ValueError:
                    shape = None
                if shape != [n] + list(plan.frame_shape):
                    other.append(f"field {plan.field!r}: array {name!r} has shape {shape}, expected "
                                 f"{[n] + list(plan.frame_shape)}")
            R = plan.outer_rows
            for o in range(-(-n // R)):
                rows = np.arange(o * R, min((o + 1) * R, n))
                try:
                    vals = self._read_rows(name, rows)
                except CorruptShardError:  # find exactly which rows
                    for r in rows:
                        try:
                            self._read_rows(name, np.array([r]))
                        except CorruptShardError as e:
                            bad.setdefault(int(r), str(e).split(": ", 1)[-1])
                    continue
                if plan.role == "length":
                    slot = self.plans[plan.field].frame_shape[0]
                    for r, v in zip(rows, vals):
                        if not 0 <= int(v) <= slot:
                            bad.setdefault(int(r), f"field {plan.field!r} frame {int(r)}: image length out of range")
                if plan.role == "code":
                    cats = len(self.categories.get(plan.field, []))
                    for r, v in zip(rows, vals):
                        if not 0 <= int(v) < cats:
                            bad.setdefault(int(r), f"field {plan.field!r} frame {int(r)}: code without a category")
            for k in [k for k in self._index if k[0] == name]:
                del self._index[k]
                self._entries.pop(k, None)
            self._close_files(name)
        return bad, other

    def holds_unfinished_frames(self) -> bool:
        """Whether any array stores inner chunks past the last complete episode (a writer killed mid-episode)."""
        n = self._num_frames
        for name, plan in self.plans.items():
            R = plan.outer_rows
            cdir = Path(self.path) / name / "c"
            outers = sorted(int(c) for c in os.listdir(cdir) if c.isdigit()) if cdir.is_dir() else []
            for o in outers:
                if (o + 1) * R <= n:
                    continue
                try:
                    idx = self._outer_index(name, o)
                except (OSError, ValueError):
                    return True
                first = max(0, n - o * R)
                if np.any(idx[first:, 0] != EMPTY):
                    return True
        return False

    def verify(self) -> list[str]:
        """Every inner chunk of every field (crc32c, decode), shapes, and episode records against attrs."""
        name = Path(self.path).name
        problems = self._coverage_problems(name)
        bad, other = self.damaged_rows()
        problems += [f"{name}: {p}" for p in other]
        if bad:
            rows = sorted(bad)
            eps = sorted({r.meta.episode_id for r in self.episodes for b in rows
                          if r.start_row <= b < r.start_row + r.num_frames})
            problems.append(f"{name}: {len(rows)} damaged frame(s) (rows {_ranges(rows)}; episodes "
                            f"{', '.join(eps) or '-'}): {bad[rows[0]]}")
        if not bad and "episode_id" in self.schema:
            try:
                problems += self._mixed_episode_ids(name, self.read_field("episode_id"))
            except CorruptShardError as e:
                problems.append(f"{name}: {str(e).split(': ', 1)[-1]}")
        self._cache.clear()
        self._cached_bytes.clear()
        return problems

    def close(self) -> None:
        self._cache.clear()
        self._cached_bytes.clear()
        self._index.clear()
        self._entries.clear()
        self._close_files()


def _read_ranges(fd: int, ent) -> list[bytes]:
    """The bytes of each (offset, nbytes) entry, in order: one pread per run of back-to-back entries (rows
    read in order), never the bytes between entries that are not asked for."""
    out: list[bytes] = []
    k = 0
    while k < len(ent):
        j = k + 1
        while j < len(ent) and int(ent[j][0]) == int(ent[j - 1][0]) + int(ent[j - 1][1]):
            j += 1
        lo, hi = int(ent[k][0]), int(ent[j - 1][0]) + int(ent[j - 1][1])
        blob = os.pread(fd, hi - lo, lo)
        out += [blob[int(off) - lo:int(off) - lo + int(nb)] for off, nb in ent[k:j]]
        k = j
    return out


class _OpenFiles:
    """Descriptors of recently read outer chunk files, shared by every reader of the process and capped, so
    a uniform random read opens no file it read lately and a dataset of many shards cannot exhaust the
    process's descriptors. The chunk loads of several shards run on threads (run_tasks): a descriptor in use
    is never closed, so a pread never lands on a number the kernel has since given to another file."""

    def __init__(self, limit: int):
        self.limit = limit
        self.fds: OrderedDict[tuple[str, str, int], list[int]] = OrderedDict()  # key -> [fd, users]
        self.lock = threading.Lock()

    def acquire(self, key: tuple[str, str, int], path: str) -> int:
        with self.lock:
            e = self.fds.get(key)
            if e is not None:
                self.fds.move_to_end(key)
                e[1] += 1
                return e[0]
        fd = os.open(path, os.O_RDONLY)
        with self.lock:
            e = self.fds.get(key)
            if e is not None:  # another thread opened it meanwhile
                os.close(fd)
                e[1] += 1
                return e[0]
            self.fds[key] = [fd, 1]
            self._trim()
        return fd

    def release(self, key: tuple[str, str, int]) -> None:
        with self.lock:
            e = self.fds.get(key)
            if e is not None:
                e[1] -= 1
            self._trim()

    def _trim(self) -> None:
        if len(self.fds) <= self.limit:
            return
        for k in [k for k, e in self.fds.items() if e[1] == 0][:len(self.fds) - self.limit]:  # oldest first
            os.close(self.fds.pop(k)[0])

    def close(self, shard: str, name: str | None = None) -> None:
        """Close the idle descriptors of a shard (of one array): the reader is closing or done with them."""
        with self.lock:
            for k in [k for k, e in self.fds.items() if k[0] == shard and (name is None or k[1] == name) and not e[1]]:
                os.close(self.fds.pop(k)[0])

    def after_fork(self) -> None:
        """In a forked child (a DataLoader worker): no thread of the parent holds the lock or a descriptor."""
        self.lock = threading.Lock()
        for e in self.fds.values():
            e[1] = 0


_OPEN_FILES = _OpenFiles(MAX_OPEN_FILES)
os.register_at_fork(after_in_child=_OPEN_FILES.after_fork)


def _why(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}" if not isinstance(e, FileNotFoundError) else "file missing"


def _ranges(rows: list[int]) -> str:
    out, start, prev = [], rows[0], rows[0]
    for r in rows[1:] + [None]:
        if r is not None and r == prev + 1:
            prev = r
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if r is not None:
            start = prev = r
    return ", ".join(out[:8]) + (" ..." if len(out) > 8 else "")
