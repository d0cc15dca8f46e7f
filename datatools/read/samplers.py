"""Batch samplers that make random access cheap on chunked shards.

A shard's big fields are chunked every `block_rows` frames, and a chunk is decoded whole. Uniform random
batches touch one chunk per sample, so each decoded chunk serves a single sample. `ChunkBatchSampler`
shuffles blocks (the rows of one chunk of one shard), then samples within a block, so every decoded chunk
serves all its rows once per epoch, while block order (and so episode and shard order) stays random.
Each batch lists its indices in storage order, so a batched read needs no reordering.
`UniformBatchSampler` is the plain baseline (what torch's RandomSampler gives): every batch a uniform draw
without replacement over the whole dataset, with the same interface (`EpochBatchSampler`: seed, set_epoch,
drop_last, the DDP rank's share); each sampler only says how one epoch is cut into batches.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any, Protocol

import numpy as np
from torch.utils.data import Sampler


class IndexedFrames(Protocol):
    """What a sampler reads of a dataset (DriveDataset has it): its sample count, the storage row of each sample
    (`anchors`: indices into `ds`, the opened dataset with `shard_of`, `row`, `shard_names` and `block_rows(i)`).
    Stated here so that the samplers need not import the torch dataset that builds its loader from them."""

    ds: Any
    anchors: np.ndarray

    def __len__(self) -> int: ...


class EpochBatchSampler(Sampler[list[int]]):
    """What every batch sampler here shares; pass one as `DataLoader(batch_sampler=...)`.

    num_replicas/rank split the batches between DDP processes (each gets every num_replicas-th batch)
    set_epoch(e)      reshuffles deterministically per epoch (seed and epoch), like DistributedSampler
    A subclass gives `_all_batches(rng)`: every batch of the epoch, before the rank's share is taken.
    """

    def __init__(self, batch_size: int, shuffle: bool, seed: int, drop_last: bool, num_replicas: int, rank: int):
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        self.batch_size, self.shuffle, self.seed = batch_size, shuffle, seed
        self.drop_last, self.num_replicas, self.rank = drop_last, num_replicas, rank
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _all_batches(self, rng: np.random.Generator) -> list[list[int]]:
        raise NotImplementedError

    def _batches(self) -> list[list[int]]:
        return self._all_batches(np.random.default_rng([self.seed, self.epoch]))[self.rank::self.num_replicas]

    def __iter__(self):
        return iter(self._batches())

    def __len__(self) -> int:
        return len(self._batches())


class ChunkBatchSampler(EpochBatchSampler):
    """Batches of dataset indices, grouped by chunk block.

    blocks_per_batch  how many distinct blocks a batch mixes (default: batch_size / block_rows, at
                      least 1); more mixing costs more decoding per sample
    """

    def __init__(self, dataset: IndexedFrames, batch_size: int, shuffle: bool = True, seed: int = 0,
                 drop_last: bool = False, blocks_per_batch: int | None = None, num_replicas: int = 1, rank: int = 0):
        super().__init__(batch_size, shuffle, seed, drop_last, num_replicas, rank)
        self.dataset = dataset
        ds = dataset.ds
        g = dataset.anchors
        shard = ds.shard_of[g]
        block_rows = np.array([ds.block_rows(i) for i in range(len(ds.shard_names))], dtype=np.int64) \
            if ds.shard_names else np.ones(1, np.int64)
        block = ds.row[g] // block_rows[shard] if len(g) else np.zeros(0, np.int64)
        key = shard.astype(np.int64) * (1 << 40) + block
        order = np.argsort(key, kind="stable")
        cuts = np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1]]) if len(g) else np.zeros(0, np.int64)
        self.blocks = np.split(order, cuts[1:]) if len(g) else []
        typical = int(np.median(block_rows)) if len(block_rows) else 1
        self.blocks_per_batch = blocks_per_batch or max(1, math.ceil(batch_size / typical))

    def _all_batches(self, rng: np.random.Generator) -> list[list[int]]:
        order = rng.permutation(len(self.blocks)) if self.shuffle else range(len(self.blocks))
        pending = deque(rng.permutation(self.blocks[i]) if self.shuffle else self.blocks[i] for i in order)
        # deal rows from `blocks_per_batch` open blocks at a time, so a batch mixes that many blocks and a
        # block is used up by consecutive batches (its chunks are decoded once, then evicted)
        take = max(1, self.batch_size // self.blocks_per_batch)
        open_blocks: list[list] = []
        batches: list[list[int]] = []
        current: list[int] = []
        while pending or open_blocks:
            while len(open_blocks) < self.blocks_per_batch and pending:
                open_blocks.append([pending.popleft(), 0])
            for blk in open_blocks:
                seg = blk[0][blk[1]:blk[1] + take]
                blk[1] += len(seg)
                current.extend(seg.tolist())
                while len(current) >= self.batch_size:
                    batches.append(sorted(current[:self.batch_size]))
                    current = current[self.batch_size:]
            open_blocks = [b for b in open_blocks if b[1] < len(b[0])]
        if current and not self.drop_last:
            batches.append(sorted(current))
        return batches


class UniformBatchSampler(EpochBatchSampler):
    """Uniform random batches (a fresh permutation of every index per epoch, cut into batches). Each batch is
    sorted into storage order, which changes how it is read, not which samples it holds."""

    def __init__(self, dataset: IndexedFrames, batch_size: int, shuffle: bool = True, seed: int = 0,
                 drop_last: bool = False, num_replicas: int = 1, rank: int = 0):
        super().__init__(batch_size, shuffle, seed, drop_last, num_replicas, rank)
        self.n = len(dataset)

    def _all_batches(self, rng: np.random.Generator) -> list[list[int]]:
        order = rng.permutation(self.n) if self.shuffle else np.arange(self.n)
        stop = self.n - self.n % self.batch_size if self.drop_last else self.n
        return [sorted(order[i:i + self.batch_size].tolist()) for i in range(0, stop, self.batch_size)]


BATCH_SAMPLERS = {"chunk": ChunkBatchSampler, "uniform": UniformBatchSampler}
