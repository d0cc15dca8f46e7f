"""Shared memory for the batches a DataLoader worker hands the main process.

A worker sends a batch through shared memory. Making that memory is most of what a batch costs here: the
kernel reserves and zeroes every page of a fresh segment (about 90 ms for a 45 MB batch of full samples,
against 10 ms to copy the same bytes into a segment already made). So:

- `Arena`: one segment of the batch's size, every tensor of the batch carved out of it (one shared-memory file
  and mapping per batch instead of one per field).
- `ArenaPool`: every DataLoader worker that collates DriveDataset batches (any DataLoader: torch's default
  collate, `drive_collate`, `DriveDataset.loader`) keeps its arenas and writes a new batch into one the main
  process has let go of. Which of them are free lives in a small shared table the worker makes, one slot per
  arena: the worker writes a token into a slot before it sends a batch from that slot's arena (`LeasedBatch`).
  The batch travels with a lease: unpickled in the main process, it becomes the plain dict it holds, and its
  lease (the table, the slot, the token and the arena's memory) goes to a registry that watches the arena's
  memory through a weak reference. Each time a batch arrives, every earlier arena that nothing refers to any more
  (the batch and every view of it dropped, or pinned and dropped) has its slot set back to 0, if the slot still
  holds that batch's token.
  A batch, or any tensor taken from it, that is kept stays valid: its arena is never written again while it
  lives; the worker makes a fresh arena instead. Each worker process has a table of its own, so the workers of
  an iterator left early and those of the next never share a slot.
- A LeasedBatch that is dropped in the worker without being sent (a collate function that builds another dict
  from it) retires its arena from the pool: whatever was taken from it may still be sent and must never be
  written over. `with_lease` hands the lease to the dict built from it instead (distill.inputs.TrainCollate).

What the scheme trusts: that a batch reaches the main process through the DataLoader's queue (one unpickle), and
that the main process does not hand its tensors to yet another process that outlives them there.
"""
from __future__ import annotations

import os
import threading

import numpy as np
import torch
from torch.multiprocessing.reductions import StorageWeakRef
from torch.utils.data import get_worker_info

SLOTS = 6  # arenas a worker keeps: its batches in flight (prefetch 2), the one in use, the ones just dropped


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


class Lease:
    """One batch's hold on a pooled arena (the worker's side): which slot, under which token."""

    def __init__(self, pool: "ArenaPool", slot: int, token: int):
        self.pool, self.slot, self.token = pool, slot, token
        self.handed = False  # pickled on its way to the main process

    def retire(self) -> None:
        if not self.handed:
            self.pool.retire(self.slot, self.token)


class ArenaPool:
    """A worker's arenas, kept across batches (see the module docstring)."""

    def __init__(self):
        self.pid = os.getpid()
        self.flags = torch.zeros(SLOTS, dtype=torch.int64).share_memory_()  # 0 = free, else the batch's token
        self.arenas: list[Arena | None] = [None] * SLOTS
        self.sent = 0

    def arena(self, nbytes: int) -> tuple[Arena, Lease | None]:
        """An arena of at least `nbytes` and its lease, or a one-off arena (lease None) when the main process
        still holds every slot's batch."""
        for slot in range(SLOTS):
            if int(self.flags[slot]) != 0:
                continue
            a = self.arenas[slot]
            if a is None or a.capacity < nbytes:
                a = self.arenas[slot] = Arena(nbytes)
            a.off = 0
            self.sent += 1
            token = (self.pid << 24) | (self.sent & 0xFFFFFF)  # unique per batch
            self.flags[slot] = token
            return a, Lease(self, slot, token)
        return Arena(nbytes), None

    def retire(self, slot: int, token: int) -> None:
        """The batch of `slot` was dropped unsent: its arena leaves the pool (what was taken from it lives on)."""
        if int(self.flags[slot]) == token:
            self.arenas[slot] = None
            self.flags[slot] = 0


_POOL: ArenaPool | None = None


def pool() -> ArenaPool | None:
    """This DataLoader worker's pool, made on first use (None outside a worker)."""
    global _POOL
    if get_worker_info() is None:
        return None
    if _POOL is None or _POOL.pid != os.getpid():
        _POOL = ArenaPool()
    return _POOL


class LeasedBatch(dict):
    """A batch collated into a pooled arena, in the worker. Pickled (on its way to the main process) it is
    rebuilt there as a plain dict, and its arena is registered to be freed once nothing refers to it."""

    def __init__(self, values: dict, arena: Arena, lease: Lease):
        super().__init__(values)
        self.arena, self.lease = arena, lease

    def __reduce__(self):
        self.lease.handed = True
        return _arrived, (dict(self), self.lease.pool.flags, self.lease.slot, self.lease.token, self.arena.buf)

    def __del__(self):
        lease = getattr(self, "lease", None)
        if lease is not None:
            lease.retire()


def with_lease(values: dict, batch: dict) -> dict:
    """`values` (a dict built from `batch`, e.g. a subset of its tensors plus new ones) under `batch`'s lease, so
    that its arena is reused once the main process drops it; `values` as it is when `batch` holds no lease."""
    if not isinstance(batch, LeasedBatch) or batch.lease is None:
        return values
    lease, batch.lease = batch.lease, None  # moved: the old dict's end no longer retires the arena
    return LeasedBatch(values, batch.arena, lease)


_HELD: list[tuple[StorageWeakRef, torch.Tensor, int, int]] = []  # the main process's leased arenas
_HELD_LOCK = threading.Lock()  # batches are unpickled by the iterator or by the pin-memory thread


def reclaim() -> None:
    """Free the slot of every leased arena whose memory nothing in this process refers to any more."""
    with _HELD_LOCK:
        held = []
        for entry in _HELD:
            ref, flags, slot, token = entry
            if not ref.expired():
                held.append(entry)
            elif int(flags[slot]) == token:
                flags[slot] = 0
        _HELD[:] = held


def _arrived(values: dict, flags: torch.Tensor, slot: int, token: int, buf: torch.Tensor) -> dict:
    """A LeasedBatch unpickled (in the main process): watch its arena's memory, free the slots of dropped ones,
    and hand the batch on as a plain dict. `buf` maps the same memory as the batch's tensors (torch rebuilds one
    storage per shared segment), and it is not kept: only the batch holds the arena."""
    reclaim()
    with _HELD_LOCK:
        _HELD.append((StorageWeakRef(buf.untyped_storage()), flags, slot, token))
    return values
