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
from datatools.store.values import output_dtype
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

    def _layout(self, n: int) -> list[tuple[str, tuple[int, ...], torch.dtype]]:
        """(key, shape, dtype) of every tensor of a batch of n samples, in the batch's key order (strings,
        which stay lists, left out)."""
        out = []
        for deltas, names in self._groups.items():
            windowed = self._windowed(deltas, names)
            lead = (n, len(deltas)) if windowed else (n,)
            for name in names:
                spec = self.ds.schema[name]
                if spec.dtype != "str":
                    dtype = output_dtype(spec, self.keep_float16)
                    out.append((name, lead + tuple(spec.shape), torch.from_numpy(np.empty(0, dtype)).dtype))
                if windowed:
                    out.append((name + PAD_SUFFIX, lead, torch.bool))
        return out

    def _windowed(self, deltas: tuple[int, ...], names: list[str]) -> bool:
        return deltas != (0,) or any(n in self.history for n in names)

    def _read(self, indices, shared: bool = False) -> dict:
        """The batch of `indices`, every tensor in batch order (the sample axis first, then a history window's).

        A group of fields without history is read straight into the batch: format v2 decodes each big frame
        into its row. Fields with history are read once per frame they need, then gathered into their windows.
        `shared` (a DataLoader worker): every tensor lies in one shared-memory arena, the worker's own to reuse
        once the main process has dropped the batch (datatools/read/arenas.py), so a batch costs no fresh
        memory (the kernel zeroes a new segment's pages: about 0.6 ms per MB here, as much as the read) and the
        read itself is the only copy; the result is then a LeasedBatch."""
        g = self.global_rows(indices)
        n = len(g)
        arena = lease = None
        if shared:
            layout = self._layout(n)
            nbytes = sum(Arena.nbytes(shape, dtype) for _, shape, dtype in layout)
            kept = pool()  # in a DataLoader worker: an arena the main process has let go of
            arena, lease = kept.arena(nbytes) if kept is not None else (Arena(nbytes), None)
            dst = {k: arena.take(shape, dtype) for k, shape, dtype in layout}
        try:
            batch = self._fill(g, dst if shared else None)
        except BaseException:
            if lease is not None:
                lease.retire()
            raise
        return batch if lease is None else LeasedBatch(batch, arena, lease)

    def _fill(self, g: np.ndarray, dst: dict | None) -> dict:
        """The batch of global rows `g`, into the tensors of `dst` (key -> tensor) or new ones."""
        batch: dict = {}
        for deltas, names in self._groups.items():
            if not self._windowed(deltas, names):
                into = {k: dst[k].numpy() for k in names if dst is not None and k in dst}
                got = self.ds.read_fields(names, g, keep_float16=self.keep_float16, out=into)
                _check_finite(self.ds, got, g)
                for k in names:
                    v = got[k]
                    batch[k] = v if isinstance(v, list) else dst[k] if k in into else torch.from_numpy(v)
                continue
            d = np.asarray(deltas)
            want = g[:, None] + d[None, :]
            rows = np.clip(want, self._first[g][:, None], self._last[g][:, None])
            unique, inverse = np.unique(rows.reshape(-1), return_inverse=True)
            got = self.ds.read_fields(names, unique, keep_float16=self.keep_float16)
            _check_finite(self.ds, got, unique)
            inv = inverse.reshape(rows.shape)
            pad = torch.from_numpy(rows != want)
            for k in names:
                v = got[k]
                if isinstance(v, list):
                    batch[k] = [[v[j] for j in row] for row in inv]
                else:
                    batch[k] = _take(torch.from_numpy(v), inv, out=None if dst is None else dst[k])
                batch[k + PAD_SUFFIX] = pad if dst is None else dst[k + PAD_SUFFIX].copy_(pad)
        return batch

    def read_batch(self, indices) -> dict:
        """A collated batch: tensors with a leading batch axis (lists for strings), in the order asked."""
        return self._read(indices)

    def __getitems__(self, indices) -> "Samples":
        # the DataLoader path: one batched read (in a worker: into one shared-memory arena); `drive_collate`
        # and torch's default collate take it as the batch, any other collate function gets per-sample views
        try:
            batch = self._read(indices, shared=get_worker_info() is not None)
        except NonFiniteValueError as e:
            if self.nonfinite != "skip":
                raise
            return SkippedBatch(str(e), len(indices))
        return Samples(batch, len(indices))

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
    function, or the whole batch at once through `drive_collate` or torch's default collate. A batch read into
    a worker's arena and never handed on whole (a collate function that stacks the views itself) leaves the
    arena's pool when this is dropped: the views may live on in what that function built."""

    def __init__(self, batch: dict, n: int):
        self._batch, self._n = batch, n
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
            self._items[i] = Sample({k: v[i] for k, v in self._batch.items()})
        return self._items[i]

    def collated(self) -> dict:
        return self._batch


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
