"""DriveDataset: a torch Dataset over open_dataset with history windows and pad masks.

History follows LeRobot's delta indices: `history={"lidar.points": [-1, 0]}` gives that field a leading
time axis of 2 frames and a `lidar.points_is_pad` bool mask; frames before the episode's first (or after
its last) repeat the edge frame and are marked as padding. Windows never cross an episode boundary.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset as TorchDataset, default_collate, get_worker_info
# default_collate's registry of element types (torch documents extending it in place: see _register_collate)
from torch.utils.data._utils.collate import collate, default_collate_fn_map

from datatools.store.reader import DatasetReader, open_dataset
from schemas import SchemaError
from schemas.errors import NonFiniteValueError

from .arenas import Arena, LeasedBatch, pool
from .samplers import BATCH_SAMPLERS

NONFINITE_POLICIES = ("stop", "skip")


def _check_finite(ds: DatasetReader, got: dict, rows: np.ndarray) -> None:
    """Refuse a batch holding NaN/inf, naming the field and the episode (a model fed NaN fails far from the
    cause, or trains on it silently)."""
    for name, v in got.items():
        if not isinstance(v, np.ndarray) or v.dtype.kind != "f" or not v.size:
            continue
        finite = np.isfinite(v.reshape(len(rows), -1)).all(axis=1)
        if not finite.all():
            row = int(rows[int(np.argmin(finite))])
            episode = ds.index["episode_id"][row].as_py()
            raise NonFiniteValueError(f"{ds.root}: field {name!r} holds NaN/inf in episode {episode!r} "
                                      f"(frame {int(ds.frame[row])})")


def _in_storage_order(where: np.ndarray, n_read: int) -> bool:
    """Whether the batch's row positions into the `n_read` rows read are exactly 0..n_read-1 (one row per
    sample, in storage order): then the read is the batch as it stands, no gather."""
    return (where.ndim == 1 and len(where) == n_read
            and (n_read == 0 or (where[0] == 0 and bool(np.all(np.diff(where) == 1)))))


class SkippedBatch:
    """What a batch holding NaN/inf reads as under `nonfinite="skip"`: its size and the reason, no values."""

    def __init__(self, reason: str, size: int):
        self.reason, self.size = reason, size

    def __len__(self) -> int:
        return self.size


PAD_SUFFIX = "_is_pad"


class DriveDataset(TorchDataset):
    """Samples of a drivekit dataset as dicts of tensors (strings stay str).

    fields     which fields to load (default: all; `exclude_privileged=True` drops ground-truth-only ones)
    history    {field: [delta, ...]} frame offsets relative to the sample, 0 = the sample itself
    trimmed    True (the defaults of docs/reference.md#episode-trimming) or {"drop_before_collision": n,
               "stuck_tail": k}: sample only rows kept by outcome trimming; history windows may still reach
               trimmed frames
    keep_float16  return f16-coded fields (teacher features) as their stored float16, not float32
    episodes   sample only rows of these episode ids (e.g. a train / validation split by episode)
    nonfinite  a batch holding NaN/inf: "stop" raises NonFiniteValueError naming the field, the episode and the
               frame; "skip" hands the DataLoader a SkippedBatch instead (the caller drops it)
    """

    def __init__(self, root, fields: list[str] | None = None, history: dict[str, list[int]] | None = None,
                 trimmed: bool | dict = False, exclude_privileged: bool = False, keep_float16: bool = False,
                 cache_dir=None, episodes=None, nonfinite: str = "stop"):
        if nonfinite not in NONFINITE_POLICIES:
            raise ValueError(f"nonfinite must be one of {NONFINITE_POLICIES}, got {nonfinite!r}")
        self.nonfinite = nonfinite
        self.ds: DatasetReader = root if isinstance(root, DatasetReader) else open_dataset(root, cache_dir)
        schema = self.ds.schema
        if fields is None:
            fields = [f.name for f in schema if not (exclude_privileged and f.privileged)]
        for name in fields:
            schema[name]  # SchemaError for an unknown field
        self.fields = list(fields)
        self.keep_float16 = keep_float16
        self.history = {k: [int(d) for d in v] for k, v in (history or {}).items()}
        for name in self.history:
            if name not in self.fields:
                raise SchemaError(f"history for {name!r}, which is not among the loaded fields")
            if not self.history[name]:
                raise SchemaError(f"history for {name!r} is empty")
        if trimmed:
            opts = trimmed if isinstance(trimmed, dict) else {}
            self.anchors = self.ds.trimmed_rows(**opts)
        else:
            self.anchors = np.arange(len(self.ds))
        if episodes is not None:
            ids = self.ds.index["episode_id"].to_numpy(zero_copy_only=False)
            self.anchors = self.anchors[np.isin(ids[self.anchors], np.asarray(list(episodes), dtype=object))]
        # episode bounds of every global row, for clamping history windows
        self._first = np.arange(len(self.ds)) - self.ds.frame
        self._last = np.arange(len(self.ds)) + self.ds.frames_to_end
        groups: dict[tuple[int, ...], list[str]] = {}
        for name in self.fields:
            groups.setdefault(tuple(self.history.get(name, [0])), []).append(name)
        self._groups = groups

    def __len__(self) -> int:
        return len(self.anchors)

    @property
    def schema(self):
        return self.ds.schema

    def global_rows(self, indices) -> np.ndarray:
        return self.anchors[np.asarray(indices, dtype=np.int64)]

    def _read(self, indices) -> tuple[dict, dict, int]:
        """Read every needed frame once, in storage order (whole-chunk copies), and say where each sample's
        frames are: returns (values of the unique rows, per-field row positions per sample, batch size).

        The read goes to private memory. In a DataLoader worker the batch reaches the main process through
        shared memory, whose pages the kernel allocates and zeroes when it is made (about 0.6 ms per MB here,
        as much as the read itself): so the batch is copied into it once, by whichever collate function builds
        the batch (torch's default collate and `drive_collate` both gather into one arena, which the worker
        reuses once the main process has dropped the batch: datatools/read/arenas.py)."""
        g = self.global_rows(indices)
        vals: dict = {}
        where: dict = {}
        for deltas, names in self._groups.items():
            d = np.asarray(deltas)
            want = g[:, None] + d[None, :]
            rows = np.clip(want, self._first[g][:, None], self._last[g][:, None])
            unique, inverse = np.unique(rows.reshape(-1), return_inverse=True)
            got = self.ds.read_fields(names, unique, keep_float16=self.keep_float16)
            _check_finite(self.ds, got, unique)
            windowed = deltas != (0,) or any(n in self.history for n in names)
            inv = inverse.reshape(rows.shape) if windowed else inverse.reshape(-1)
            for n in names:
                v = got[n]
                where[n] = inv
                vals[n] = v if isinstance(v, list) else torch.from_numpy(v)
                if windowed:
                    vals[n + PAD_SUFFIX] = torch.from_numpy(rows != want)
                    where[n + PAD_SUFFIX] = None
        return vals, where, len(g)

    @staticmethod
    def _sample(vals: dict, where: dict, i: int) -> dict:
        out = {}
        for k, v in vals.items():
            w = where[k]
            if w is None:  # pad masks and values gathered in batch order are per sample already
                out[k] = v[i]
            elif isinstance(v, list):
                out[k] = [v[j] for j in w[i]] if np.ndim(w[i]) else v[w[i]]
            elif np.ndim(w[i]):
                out[k] = _take(v, w[i])
            else:
                out[k] = v[int(w[i])]  # a view: the collate function makes the only copy
        return out

    @staticmethod
    def _collated(vals: dict, where: dict, shared: bool = False) -> dict:
        """The batch in the order asked: rows asked out of storage order (uniform batches) and history windows
        are gathered. `shared` (a DataLoader worker): every tensor of the batch goes into one shared-memory
        arena (torch would otherwise make a shared-memory file per tensor), one the worker keeps and reuses once
        the main process has dropped the batch written there before (datatools/read/arenas.py)."""
        out = dict.fromkeys(vals)  # the batch's keys in the read's order
        plan = {}  # tensor name -> the row positions to gather (None: the value as it is)
        for k, v in vals.items():
            w = where[k]
            if isinstance(v, list):  # strings
                out[k] = v if w is None else [[v[j] for j in row] if np.ndim(row) else v[row] for row in w]
            elif w is None or _in_storage_order(w, len(v)):
                plan[k] = None  # pad masks, values already in batch order, reads that are the batch
            else:
                plan[k] = np.asarray(w)
        if not shared:
            for k, rows in plan.items():
                out[k] = vals[k] if rows is None else _take(vals[k], rows)
            return out
        shapes = {k: tuple(vals[k].shape) if rows is None else tuple(rows.shape) + tuple(vals[k].shape[1:])
                  for k, rows in plan.items()}
        nbytes = sum(Arena.nbytes(shapes[k], vals[k].dtype) for k in plan)
        kept = pool()  # in a DataLoader worker: an arena the main process has let go of
        arena, lease = kept.arena(nbytes) if kept is not None else (Arena(nbytes), None)
        for k, rows in plan.items():
            dst = arena.take(shapes[k], vals[k].dtype)
            out[k] = dst.copy_(vals[k]) if rows is None else _take(vals[k], rows, out=dst)
        return out if lease is None else LeasedBatch(out, arena, lease)

    def read_batch(self, indices) -> dict:
        """A collated batch: tensors with a leading batch axis (lists for strings), in the order asked."""
        vals, where, _ = self._read(indices)
        return self._collated(vals, where)

    def __getitems__(self, indices) -> "Samples":
        # the DataLoader path: one batched read; `drive_collate` takes the batch as read (gathered, in a
        # worker into one shared-memory arena), the default collate function gets per-sample views of the read
        # (and makes the only copy, into shared memory in a worker)
        try:
            vals, where, n = self._read(indices)
        except NonFiniteValueError as e:
            if self.nonfinite != "skip":
                raise
            return SkippedBatch(str(e), len(indices))
        return Samples(vals, where, n)

    def loader(self, batch_size: int, num_workers: int = 0, shuffle: bool = True, seed: int = 0,
               sampler: str = "chunk", **kw):
        """A DataLoader over this dataset with drive_collate and batches of `sampler`: "chunk" (ChunkBatchSampler:
        a few blocks of consecutive frames per batch, the cheap read) or "uniform" (UniformBatchSampler: uniform
        random batches). Its workers, like those of any DataLoader over a DriveDataset, reuse the shared memory
        of batches the caller has dropped (datatools/read/arenas.py); a batch kept stays valid."""
        if sampler not in BATCH_SAMPLERS:
            raise ValueError(f"sampler must be one of {sorted(BATCH_SAMPLERS)}, got {sampler!r}")
        opts = ("drop_last", "num_replicas", "rank") + (("blocks_per_batch",) if sampler == "chunk" else ())
        batches = BATCH_SAMPLERS[sampler](self, batch_size, shuffle=shuffle, seed=seed,
                                          **{k: kw.pop(k) for k in opts if k in kw})
        kw.setdefault("persistent_workers", num_workers > 0)
        return DataLoader(self, batch_sampler=batches, num_workers=num_workers, collate_fn=drive_collate, **kw)

    def __getitem__(self, i: int) -> dict:
        got = self.__getitems__([i])
        if isinstance(got, SkippedBatch):
            raise NonFiniteValueError(got.reason)
        return got[0]


def _take(v: torch.Tensor, rows, out: torch.Tensor | None = None) -> torch.Tensor:
    """v's rows at `rows` (any shape of row positions; the result has that shape in front of v's own rows), into
    `out` when given. index_select copies whole rows: indexing with a tensor (v[idx]) gathers element by element,
    2-10x slower for the big uint8 and float fields."""
    rows = np.asarray(rows)
    flat = torch.from_numpy(rows.reshape(-1).astype(np.int64, copy=False))
    shape = tuple(rows.shape) + tuple(v.shape[1:])
    if out is None:
        return torch.index_select(v, 0, flat).view(shape)
    torch.index_select(v, 0, flat, out=out.view((flat.numel(),) + tuple(v.shape[1:])))
    return out


class Sample(dict):
    """One sample of a batched read: a dict of views into the read. Its own type so that torch's default_collate
    knows it (see _register_collate) and takes the read it came from as the batch."""


class Samples(Sequence):
    """The samples of one batched read: per-sample dicts (views, each built on first use) for any collate
    function, or the whole batch at once through `drive_collate` or torch's default collate."""

    def __init__(self, vals: dict, where: dict, n: int):
        self._vals, self._where, self._n = vals, where, n
        self._items: list[Sample | None] = [None] * n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(self._n))]
        if not -self._n <= i < self._n:
            raise IndexError(f"sample {i} of a batch of {self._n}")
        i %= self._n
        if self._items[i] is None:
            self._items[i] = Sample(DriveDataset._sample(self._vals, self._where, i))
        return self._items[i]

    def collated(self) -> dict:
        return DriveDataset._collated(self._vals, self._where, shared=get_worker_info() is not None)


def _collate_samples(batch, *, collate_fn_map=None):
    """default_collate's function for Sample elements: a batched read's Samples is collated as read (one copy,
    gathered into one shared-memory arena in a worker: what drive_collate does); any other sequence of Sample
    dicts (a user's list of dataset[i]) as the plain dicts they are."""
    if isinstance(batch, Samples):
        return batch.collated()
    return collate([dict(s) for s in batch], collate_fn_map=collate_fn_map)


def _register_collate() -> None:
    """Teach torch's default_collate the Sample type, the extension torch's `collate` documents (in-place
    update of default_collate_fn_map): a plain DataLoader over a DriveDataset, no collate_fn given, then
    collates a batch the way drive_collate does instead of stacking per-sample views. Only Sample elements
    are affected: the map is looked up by the batch's first element's exact type, then by subclass."""
    default_collate_fn_map.setdefault(Sample, _collate_samples)


_register_collate()


def drive_collate(batch):
    """collate_fn for DataLoaders over a DriveDataset: a batched read is already a batch (one copy fewer
    than stacking per-sample views); anything else goes to torch's default_collate."""
    if isinstance(batch, Samples):
        return batch.collated()
    if isinstance(batch, SkippedBatch):
        return batch
    return default_collate(batch)
