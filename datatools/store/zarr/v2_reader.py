"""Zarr shards, format version 2: the reader (see v2_layout for the layout).

The reader parses the group's zarr.json once, caches each outer chunk's index, and reads and decodes exactly
the inner chunks asked for (pread + zstd + crc32c), without zarr's event loop; `damaged_rows` finds damage
frame by frame, which is what salvage copies around.
"""
from __future__ import annotations

import functools
import itertools
import os
import threading
from collections import OrderedDict
from pathlib import Path

import crc32c as _crc
import numpy as np
import zarr

from schemas import CorruptShardError, FrameSchema, SchemaError, UnknownVersionError

from ..base import IMAGE_CODECS, EncodedImage, EpisodeRecord
from ..images import decode_image
from ..values import alloc_output, check_field_list, consecutive, copy_into
from .common import SHARD_VERSION_V2, ReaderCommon, dir_nbytes, group_meta, read_json
from .v2_layout import (EMPTY, V2_BLOCK_ROWS, ArrayPlan, chunk_key, decode_inner, decode_inner_into,
                        parse_index)

MAX_OPEN_FILES = 256  # outer chunk files the readers of a process keep open (see _OpenFiles)
SMALL_BLOCK_BYTES = 64 << 20  # small arrays' outer chunks the readers of a process keep (see _Blocks): ~70k frames


class ZarrShardReaderV2(ReaderCommon):
    """Reads a committed v2 shard (or, for salvage, the complete episodes of a temp one)."""

    ITER_BLOCK = 64  # iter_frames reads 64 frames at a time, whatever the shard's block_rows

    def __init__(self, path, schema: FrameSchema | None = None, *, allow_incomplete: bool = False,
                 meta: dict | None = None):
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
        self._uid = next(_READER_IDS)  # this reader's key into _BLOCKS (a shard rewritten in place is reopened)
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

    def _entries_of(self, name: str, outer: int) -> list:
        """The (offset, nbytes) index entries of array `name`'s outer chunk `outer`, as Python ints, kept per
        reader (the per-row lookups of a read work on these)."""
        ent = self._entries.get((name, outer))
        if ent is None:
            ent = self._entries[(name, outer)] = self._outer_index(name, outer).tolist()
        return ent

    def _close_files(self, name: str | None = None) -> None:
        _OPEN_FILES.close(self.path, name)

    def _runs(self, name: str, rows: list[int]):
        """(rows, their index entries, their bytes) for each run of back-to-back inner chunks of one array at
        `rows` (sorted Python ints, repeats allowed), in order: one pread per run, never the bytes between
        entries not asked for. A missing or unreadable chunk raises CorruptShardError.

        The per-row cost is what a uniform random read pays for every array of a sample, so this works on
        Python ints and kept file descriptors (no Path objects, no numpy bookkeeping per row)."""
        plan = self.plans[name]
        R = plan.outer_rows
        for o, k, j in _outer_groups(rows, R):
            sel = rows[k:j]
            key = (self.path, name, o)
            try:
                ent = self._entries_of(name, o)
                ent = [ent[r - o * R] for r in sel]
                for r, (off, _) in zip(sel, ent):
                    if off == EMPTY:
                        raise CorruptShardError(f"{self.path}: field {plan.field!r} frame {r} missing "
                                                f"(array {name!r}: inner chunk not stored)")
                fd = _OPEN_FILES.acquire(key, os.path.join(self.path, name, chunk_key(plan, o)))
                try:
                    runs = [(sel, ent, os.pread(fd, ent[0][1], ent[0][0]))] if len(sel) == 1 else \
                        _read_ranges(fd, sel, ent)
                finally:
                    _OPEN_FILES.release(key)
            except (OSError, ValueError) as e:
                raise CorruptShardError(f"{self.path}: field {plan.field!r} frames {sel[0]}-{sel[-1]} "
                                        f"unreadable (array {name!r}, outer chunk {o}: {_why(e)})") from None
            yield from runs

    def _blobs(self, name: str, rows: list[int]):
        """(row, inner chunk bytes) of one array at `rows` (sorted Python ints), in order."""
        for sel, ent, blob in self._runs(name, rows):
            if len(sel) == 1:
                yield sel[0], blob
                continue
            lo = ent[0][0]
            view = memoryview(blob)
            for r, (off, nb) in zip(sel, ent):
                yield r, view[off - lo:off - lo + nb]

    def _read_rows(self, name: str, rows) -> list[np.ndarray]:
        """Decoded values of one array at `rows` (sorted unique), each raising CorruptShardError on damage."""
        plan = self.plans[name]
        out = []
        for r, data in self._blobs(name, [int(r) for r in rows]):
            try:
                out.append(decode_inner(plan, data))
            except Exception as e:
                raise self._bad(plan, r, e) from None
        return out

    def _bad(self, plan: ArrayPlan, r: int, e: BaseException) -> CorruptShardError:
        return CorruptShardError(f"{self.path}: field {plan.field!r} frame {r} unreadable (array {plan.name!r}: "
                                 f"{_why(e)})")

    def _values_into(self, plan: ArrayPlan, rows: list[int], pos: list[int], dst: np.ndarray) -> None:
        """Frames `rows` (sorted) of one array decoded into dst[pos]: straight from zstd into each row (float16
        storage cast on the way, through one frame-sized buffer); uncompressed frames a run at a time, each
        frame's crc32c checked."""
        if plan.level is not None:
            buf = np.empty(plan.frame_shape, plan.np_dtype) if dst.dtype != plan.np_dtype else None
            for p, (r, data) in zip(pos, self._blobs(plan.name, rows)):
                try:
                    decode_inner_into(plan, data, dst[p] if buf is None else buf)
                except Exception as e:
                    raise self._bad(plan, r, e) from None
                if buf is not None:
                    copy_into(dst, slice(p, p + 1), buf[None])
            return
        nb = plan.frame_nbytes
        R = plan.outer_rows
        for o, k, j in _outer_groups(rows, R):
            sel, at = rows[k:j], pos[k:j]
            where = slice(at[0], at[-1] + 1) if consecutive(np.asarray(at)) else at
            block = self._block(plan, o)
            if block is None:  # not laid out back to back: row by row, which says what is wrong
                vals = np.stack(self._read_rows(plan.name, sel))
            else:
                first, raw, checked = block
                idx = [r - o * R - first for r in sel]
                if min(idx) < 0 or max(idx) >= len(raw):
                    vals = np.stack(self._read_rows(plan.name, sel))  # a row not stored: raises, naming it
                else:
                    for i, r in zip(idx, sel):
                        if not checked[i]:
                            if _crc.crc32c(raw[i, :nb]) != int(raw[i, nb:].view("<u4")[0]):
                                raise self._bad(plan, r, ValueError("crc32c mismatch"))
                            checked[i] = True
                    vals = raw[idx, :nb].view(plan.np_dtype).reshape((len(sel),) + plan.frame_shape)
            copy_into(dst, where, vals)

    def _block(self, plan: ArrayPlan, o: int):
        """(first row, (rows, frame bytes + crc) uint8 array, crc-checked flags) of an uncompressed array's
        outer chunk, read whole once and kept (process-wide, up to SMALL_BLOCK_BYTES, least recently used
        first out): a small field's frames are a few bytes each, so a uniform random read would otherwise pay a
        pread per array per sample. Each frame's crc32c is checked when it is first read. None when the
        inner chunks are not back to back with one size (then the caller reads row by row)."""
        key = (self._uid, plan.name, o)
        got = _BLOCKS.get(key)
        if got is not None:
            return got
        try:
            ent = self._entries_of(plan.name, o)
        except (OSError, ValueError):
            return None
        w = plan.frame_nbytes + 4
        stored = [i for i, (off, _) in enumerate(ent) if off != EMPTY]
        if not stored:
            return None
        first, last = stored[0], stored[-1]
        base = ent[first][0]
        if any(ent[i] != [base + (i - first) * w, w] for i in range(first, last + 1)):
            return None
        fkey = (self.path, plan.name, o)
        try:
            fd = _OPEN_FILES.acquire(fkey, os.path.join(self.path, plan.name, chunk_key(plan, o)))
            try:
                blob = os.pread(fd, (last - first + 1) * w, base)
            finally:
                _OPEN_FILES.release(fkey)
        except OSError:
            return None
        if len(blob) != (last - first + 1) * w:
            return None
        got = (first, np.frombuffer(blob, np.uint8).reshape(last - first + 1, w), np.zeros(last - first + 1, bool))
        _BLOCKS.put(key, got, len(blob))
        return got

    def _small(self, name: str, rows: list[int]) -> np.ndarray:
        """The frames `rows` (sorted) of a small array (an image's byte counts, a string's codes)."""
        plan = self.plans[name]
        got = np.empty((len(rows),) + plan.frame_shape, plan.np_dtype)
        self._values_into(plan, rows, list(range(len(rows))), got)
        return got

    def chunk_tasks(self, names, rows) -> list:
        """Nothing to fetch ahead: every frame is decoded into its place by read_fields (see fill_tasks)."""
        return []

    def fill_tasks(self, names, rows, out: dict, out_pos) -> list:
        """One callable that reads `rows` of `names` into out[name][out_pos]: the whole read of this shard, for
        DatasetReader.read_fields to run beside other shards'."""
        return [functools.partial(self.read_fields, list(names), rows, out=out, out_pos=out_pos)]

    def read_fields(self, names, rows=None, *, encoded: bool = False, out: dict | None = None,
                    out_pos: np.ndarray | None = None) -> dict:
        """Values of several fields for `rows`, in any order, repeats allowed (see ZarrShardReader v1: same
        contract).

        Every frame is decoded into its place in `out`, and no decoded frame is kept between reads (a process
        rarely reads a frame twice: uniform batches, a chunk block per batch): no buffer and no copy per frame
        beyond the output itself, and a reader's memory does not grow with what it has read."""
        names = list(names)
        for n in names:
            if n not in self.schema:
                raise SchemaError(f"shard has no field {n!r}")
        rows = self._rows(rows)
        if out is None:
            out = {n: alloc_output(self.schema[n], len(rows), encoded) for n in names}
            out_pos = np.arange(len(rows))
        order = np.argsort(rows, kind="stable")
        srt = rows[order].tolist()
        pos = np.asarray(out_pos)[order].tolist()
        for name in names:
            spec = self.schema[name]
            arrays = self._arrays_of[name]
            plan = self.plans[arrays[0]]
            dst = out[name]
            if not srt:
                continue
            if spec.codec in IMAGE_CODECS:
                lengths = self._small(arrays[1], srt).tolist()
                slot = np.empty(plan.frame_shape, np.uint8)
                for p, n, (r, data) in zip(pos, lengths, self._blobs(plan.name, srt)):
                    try:
                        decode_inner_into(plan, data, slot)
                    except Exception as e:
                        raise self._bad(plan, r, e) from None
                    if not 0 <= n <= slot.size:
                        raise CorruptShardError(f"{self.path}: field {name!r} frame {r}: image length {n} "
                                                f"outside its {slot.size}-byte slot")
                    if encoded:
                        dst[p] = EncodedImage(slot[:n].tobytes(), spec.codec)
                        continue
                    try:
                        decode_image(slot[:n], spec.shape, out=dst[p])
                    except CorruptShardError as e:
                        raise CorruptShardError(f"{self.path}: field {name!r}: {e}") from None
            elif spec.dtype == "str":
                cats = self.categories.get(name, [])
                for p, r, c in zip(pos, srt, self._small(arrays[0], srt).tolist()):
                    if not 0 <= c < len(cats):
                        raise CorruptShardError(f"{self.path}: field {name!r} frame {r}: code {c} has no "
                                                "category")
                    dst[p] = cats[c]
            else:
                self._values_into(plan, srt, pos, dst)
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
        return problems

    def close(self) -> None:
        self._index.clear()
        self._entries.clear()
        _BLOCKS.drop(self._uid)
        self._close_files()


def _outer_groups(rows: list[int], outer_rows: int):
    """(outer chunk, start, end) of each run of `rows` (sorted) that lies in one outer chunk file."""
    k = 0
    while k < len(rows):
        o = rows[k] // outer_rows
        j = k
        while j < len(rows) and rows[j] // outer_rows == o:
            j += 1
        yield o, k, j
        k = j


def _read_ranges(fd: int, rows: list[int], ent) -> list[tuple[list[int], list, bytes]]:
    """(rows, entries, bytes) of each run of back-to-back (offset, nbytes) entries, in order: one pread per
    run (rows read in order), never the bytes between entries that are not asked for."""
    out = []
    k = 0
    while k < len(ent):
        j = k + 1
        while j < len(ent) and ent[j][0] == ent[j - 1][0] + ent[j - 1][1]:
            j += 1
        lo, hi = ent[k][0], ent[j - 1][0] + ent[j - 1][1]
        out.append((rows[k:j], ent[k:j], os.pread(fd, hi - lo, lo)))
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


class _Blocks:
    """The small arrays' outer chunks kept by every reader of the process (see ZarrShardReaderV2._block), least
    recently used dropped first beyond `limit` bytes."""

    def __init__(self, limit: int):
        self.limit, self.bytes = limit, 0
        self.items: OrderedDict = OrderedDict()
        self.lock = threading.Lock()

    def get(self, key):
        with self.lock:
            got = self.items.get(key)
            if got is not None:
                self.items.move_to_end(key)
            return None if got is None else got[0]

    def put(self, key, value, nbytes: int) -> None:
        with self.lock:
            if key in self.items:
                return
            self.items[key] = (value, nbytes)
            self.bytes += nbytes
            while self.bytes > self.limit and len(self.items) > 1:
                _, (_, n) = self.items.popitem(last=False)
                self.bytes -= n

    def drop(self, uid: int) -> None:
        with self.lock:
            for k in [k for k in self.items if k[0] == uid]:
                self.bytes -= self.items.pop(k)[1]

    def after_fork(self) -> None:
        self.lock = threading.Lock()


_BLOCKS = _Blocks(SMALL_BLOCK_BYTES)
os.register_at_fork(after_in_child=_BLOCKS.after_fork)
_READER_IDS = itertools.count()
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
