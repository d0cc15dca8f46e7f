"""DriveDataset.loader's workers reuse the shared memory of dropped batches (datatools/read/arenas.py): real
DataLoader workers, real shared memory, values compared with the stored frames."""
from __future__ import annotations

import os

import pytest
import torch
from torch.utils.data import DataLoader

from datatools.read import DriveDataset, drive_collate
from datatools.read.arenas import ARENA_MARK
from datatools.store import EpisodeOutcome
from helpers.store import episodes, small_schema, write

FIELDS = ["episode_id", "step", "bev.masks", "teacher.cnn3", "lidar.points", "rule_override"]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("arenas") / "ds"
    schema = small_schema()
    eps = episodes(schema, 4, 18)
    write(root, schema, eps, outcomes=[EpisodeOutcome("success", 1.0, len(ep)) for ep in eps], max_shard_frames=30)
    return root, {(f["episode_id"], int(f["step"])): f for ep in eps for f in ep}


def _segment(t: torch.Tensor) -> int:
    """The inode of the shared-memory file behind a tensor the main process received."""
    fd, _ = t.untyped_storage()._share_fd_cpu_()
    return os.fstat(fd).st_ino


def _check(batch, frames) -> None:
    assert ARENA_MARK not in batch
    for k, ep_id in enumerate(batch["episode_id"]):
        want = frames[(ep_id, int(batch["step"][k]))]
        assert torch.equal(batch["bev.masks"][k], torch.from_numpy(want["bev.masks"]))
        assert torch.equal(batch["lidar.points"][k], torch.from_numpy(want["lidar.points"]).to(batch["lidar.points"].dtype))


@pytest.mark.parametrize("sampler", ["uniform", "chunk"])
def test_workers_write_new_batches_into_the_memory_of_dropped_ones(root, sampler):
    root, frames = root
    dd = DriveDataset(root, fields=FIELDS)
    loader = dd.loader(4, num_workers=2, sampler=sampler, seed=1)
    segments, batches, seen = set(), 0, set()
    for _ in range(3):  # persistent workers: one pool per worker across the epochs
        for batch in loader:
            _check(batch, frames)
            tensors = [v for v in batch.values() if torch.is_tensor(v)]
            assert len({t.untyped_storage().data_ptr() for t in tensors}) == 1  # one arena per batch
            segments.add(_segment(tensors[0]))
            seen.update((e, int(s)) for e, s in zip(batch["episode_id"], batch["step"]))
            batches += 1
    assert seen == set(frames) and batches == 3 * len(loader)
    slots = loader.arena_flags.numel()
    assert batches > 2 * slots and len(segments) <= slots  # reused: at most one segment per slot


def test_a_batch_kept_is_never_written_over(root):
    root, frames = root
    dd = DriveDataset(root, fields=FIELDS)
    loader = dd.loader(4, num_workers=2, sampler="uniform", seed=2)
    it = iter(loader)
    kept = next(it)
    kept_copy = {k: v.clone() if torch.is_tensor(v) else list(v) for k, v in kept.items()}
    view = next(it)["bev.masks"][1:3]  # a view of a batch that is otherwise dropped at once
    view_copy = view.clone()
    for _ in range(3):
        for batch in loader:
            _check(batch, frames)
    for k, v in kept_copy.items():
        assert torch.equal(kept[k], v) if torch.is_tensor(v) else kept[k] == v, k
    assert torch.equal(view, view_copy)
    _check(kept, frames)
    # an epoch left early while a new one starts (workers restarting each epoch): the old iterator's workers may
    # still run, and the new ones never take the slots of the batch still held from the old
    loader = dd.loader(4, num_workers=2, sampler="uniform", seed=4, persistent_workers=False)
    old = iter(loader)
    held = next(old)
    held_copy = held["bev.masks"].clone()
    tables = {id(loader.arena_flags)}
    for batch in loader:
        _check(batch, frames)
    tables.add(id(loader.arena_flags))
    assert len(tables) == 2 and torch.equal(held["bev.masks"], held_copy)
    del old


def test_workers_that_restart_every_epoch_and_a_plain_dataloader_read_the_stored_frames(root):
    root, frames = root
    dd = DriveDataset(root, fields=FIELDS)
    loader = dd.loader(4, num_workers=2, sampler="uniform", seed=3, persistent_workers=False)
    for _ in range(2):
        n = 0
        for batch in loader:
            _check(batch, frames)
            n += len(batch["step"])
        assert n == len(dd)
    plain = DataLoader(dd, batch_size=4, num_workers=1, collate_fn=drive_collate)  # no pool: a fresh arena each
    assert sum(len(b["step"]) for b in plain if _check(b, frames) is None) == len(dd)
    with pytest.raises(ValueError, match="sampler must be one of"):
        dd.loader(4, sampler="random")
