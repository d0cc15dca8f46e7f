"""Shared memory for the batches a DataLoader worker hands the main process.

A worker sends a batch through shared memory. Making that memory is most of what a batch costs here: the
kernel reserves and zeroes every page of a fresh segment (about 90 ms for a 45 MB batch of full samples,
against 10 ms to copy the same bytes into a segment already made). So:

- `Arena`: one segment of the batch's size, every tensor of the batch carved out of it (one shared-memory file
  and mapping per batch instead of one per field).
- `ArenaPool` (a worker of `DriveDataset.loader`): the worker keeps its arenas and writes a new batch into one
  the main process has let go of. Which arenas are free lives in a small shared table made by the loader, one
  row per worker: the worker writes a token into an arena's slot before it sends a batch from it; the main
  process (`ReclaimingLoader`) watches the batch's memory through a weak reference and, once nothing refers
  to it any more (the batch and every view of it dropped), sets the slot back to 0 if it still holds that
  token. Each start of workers gets a table of its own (workers of an epoch left early may still be running).
  A batch, or any tensor taken from it, that is kept stays valid: its arena is never written again while it
  lives; the worker makes a fresh arena instead. A plain DataLoader over a DriveDataset makes a fresh arena
  per batch, as before.
"""
from __future__ import annotations

import os

import numpy as np
import torch
from torch.multiprocessing.reductions import StorageWeakRef
from torch.utils.data import DataLoader, get_worker_info

ARENA_MARK = "__arena__"  # (worker, slot, token) of a pooled batch; the loader takes it out before yielding


class Arena:
    """Tensors for one batch carved out of one shared-memory segment. The segment is created in shared memory
    directly, as torch's own collate does: `tensor.share_memory_()` would allocate it privately first and copy
    it over (about 3x the CPU)."""

    ALIGN = 64

    def __init__(self, nbytes: int):
        self.capacity = max(int(nbytes), self.ALIGN)
        empty = torch.empty(0, dtype=torch.uint8)
        self.buf = empty.new(empty._typed_storage()._new_shared(self.capacity))
        self.off = 0

    @staticmethod
    def _raw(shape, dtype: torch.dtype) -> int:
        return int(np.prod(shape, dtype=np.int64)) * torch.empty((), dtype=dtype).element_size()

    @classmethod
    def nbytes(cls, shape, dtype: torch.dtype) -> int:
        """Bytes `take` uses for a tensor of this shape (aligned, so every tensor starts on a 64-byte boundary)."""
        return -(-cls._raw(shape, dtype) // cls.ALIGN) * cls.ALIGN

    def take(self, shape, dtype: torch.dtype) -> torch.Tensor:
        n = self._raw(shape, dtype)
        t = self.buf[self.off:self.off + n].view(dtype).view(shape)  # a segment too small fails here, loudly
        self.off += self.nbytes(shape, dtype)
        return t


class ArenaPool:
    """A worker's arenas, kept across batches (see the module docstring). `flags`: the loader's shared table
    (workers x slots, int64; 0 = free); `worker`: this worker's row."""

    def __init__(self, flags: torch.Tensor, worker: int):
        self.flags, self.worker = flags, worker
        self.arenas: list[Arena | None] = [None] * flags.shape[1]
        self.sent = 0

    def arena(self, nbytes: int) -> tuple[Arena, tuple[int, int, int] | None]:
        """An arena of at least `nbytes` and its mark for the batch, or a one-off arena (mark None) when the main
        process still holds every slot's batch."""
        row = self.flags[self.worker]
        for slot in range(row.numel()):
            if int(row[slot]) != 0:
                continue
            a = self.arenas[slot]
            if a is None or a.capacity < nbytes:
                a = self.arenas[slot] = Arena(nbytes)
            a.off = 0
            self.sent += 1
            token = (os.getpid() << 24) | (self.sent & 0xFFFFFF)  # unique per send, and per worker process
            row[slot] = token
            return a, (self.worker, slot, token)
        return Arena(nbytes), None


_POOL: ArenaPool | None = None  # set in a worker of a ReclaimingLoader


def pool() -> ArenaPool | None:
    """This worker's pool (None outside a ReclaimingLoader's workers)."""
    return _POOL if get_worker_info() is not None else None


class _StartPool:
    """worker_init_fn of a ReclaimingLoader: the worker's pool, then the caller's own worker_init_fn."""

    def __init__(self, flags: torch.Tensor, then=None):
        self.flags, self.then = flags, then

    def __call__(self, worker_id: int) -> None:
        global _POOL
        _POOL = ArenaPool(self.flags, worker_id)
        if self.then is not None:
            self.then(worker_id)


class ReclaimingLoader(DataLoader):
    """A DataLoader whose workers reuse the shared memory of the batches the main process has dropped (module
    docstring). Its batches are plain dicts, as from any DataLoader over a DriveDataset with drive_collate."""

    def __init__(self, dataset, *, num_workers: int = 0, prefetch_factor: int | None = None, worker_init_fn=None,
                 **kw):
        self._slots = (prefetch_factor or 2) + 3  # the batches in flight, the one being used, the one just drawn
        self._rows = max(num_workers, 1)
        self.arena_flags = self._table()
        self._held: list[tuple[StorageWeakRef, torch.Tensor, int, int, int]] = []
        self._start = _StartPool(self.arena_flags, worker_init_fn) if num_workers > 0 else None
        super().__init__(dataset, num_workers=num_workers, prefetch_factor=prefetch_factor,
                         worker_init_fn=self._start or worker_init_fn, **kw)

    def _table(self) -> torch.Tensor:
        return torch.zeros((self._rows, self._slots), dtype=torch.int64).share_memory_()

    def __iter__(self):
        if self._start is not None and not (self.persistent_workers and self._iterator is not None):
            # new workers: a table of their own, so that workers of an iterator still alive (an epoch left
            # early) never share a slot row with them
            self.arena_flags = self._start.flags = self._table()
        return _Reclaiming(super().__iter__(), self, self.arena_flags)

    def reclaim(self) -> None:
        """Free the slot of every batch whose memory nothing refers to any more."""
        held = []
        for entry in self._held:
            ref, flags, worker, slot, token = entry
            if not ref.expired():
                held.append(entry)
            elif int(flags[worker, slot]) == token:
                flags[worker, slot] = 0
        self._held = held

    def received(self, batch, flags: torch.Tensor):
        """Take a batch's mark out and watch its memory (`flags`: the table of the workers that made it)."""
        if not isinstance(batch, dict) or ARENA_MARK not in batch:
            return batch
        worker, slot, token = batch.pop(ARENA_MARK)
        t = next((v for v in batch.values() if torch.is_tensor(v)), None)
        if t is None or t.is_pinned():  # pinned: the pin thread copied it and dropped the shared memory
            if int(flags[worker, slot]) == token:
                flags[worker, slot] = 0
        else:
            self._held.append((StorageWeakRef(t.untyped_storage()), flags, worker, slot, token))
        return batch


class _Reclaiming:
    """The iterator of a ReclaimingLoader: before each batch, the slots of dropped batches are freed."""

    def __init__(self, it, loader: ReclaimingLoader, flags: torch.Tensor):
        self.it, self.loader, self.flags = it, loader, flags

    def __iter__(self):
        return self

    def __len__(self) -> int:
        return len(self.it)

    def __next__(self):
        self.loader.reclaim()
        return self.loader.received(next(self.it), self.flags)
