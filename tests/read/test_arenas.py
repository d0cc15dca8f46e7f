"""DataLoader workers over a DriveDataset reuse the shared memory of dropped batches (datatools/read/arenas.py):
DriveDataset.loader and plain DataLoaders, real workers, real shared memory, values compared with the stored
frames."""
from __future__ import annotations

import os

import pytest
import torch
from torch.utils.data import DataLoader

from datatools.read import DriveDataset, drive_collate, with_lease
from datatools.read.arenas import SLOTS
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
    assert type(batch) is dict and set(batch) == set(FIELDS)  # the plain batch: no lease, no extra key
    for k, ep_id in enumerate(batch["episode_id"]):
        want = frames[(ep_id, int(batch["step"][k]))]
        assert torch.equal(batch["bev.masks"][k], torch.from_numpy(want["bev.masks"]))
        assert torch.equal(batch["lidar.points"][k], torch.from_numpy(want["lidar.points"]).to(batch["lidar.points"].dtype))


def _rebuilt(samples):
    """A user's collate function that builds a dict of its own from the collated batch (the lease is left behind)."""
    return {k: v for k, v in drive_collate(samples).items()}


def _rebuilt_with_lease(samples):
    batch = drive_collate(samples)
    return with_lease({k: v for k, v in batch.items()}, batch)


LOADERS = {
    "loader-uniform": lambda dd, seed: dd.loader(4, num_workers=2, sampler="uniform", seed=seed),
    "loader-chunk": lambda dd, seed: dd.loader(4, num_workers=2, sampler="chunk", seed=seed),
    # torch's default collate (the Sample type is registered with it) and a user's collate passing the lease on
    "plain": lambda dd, seed: DataLoader(dd, batch_size=4, shuffle=True, num_workers=2, persistent_workers=True,
                                         generator=torch.Generator().manual_seed(seed)),
    "plain-with-lease": lambda dd, seed: DataLoader(dd, batch_size=4, shuffle=True, num_workers=2,
                                                    persistent_workers=True, collate_fn=_rebuilt_with_lease,
                                                    generator=torch.Generator().manual_seed(seed)),
}


@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_workers_write_new_batches_into_the_memory_of_dropped_ones(root, kind):
    root, frames = root
    dd = DriveDataset(root, fields=FIELDS)
    loader = LOADERS[kind](dd, 1)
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
    slots = 2 * SLOTS  # two workers
    assert batches > 2 * slots and len(segments) <= slots  # reused: at most one segment per slot


def test_a_collate_function_that_leaves_the_lease_behind_gets_fresh_memory_and_the_right_values(root):
    root, frames = root
    dd = DriveDataset(root, fields=FIELDS)
    loader = DataLoader(dd, batch_size=4, shuffle=True, num_workers=2, persistent_workers=True, collate_fn=_rebuilt)
    kept = []
    for _ in range(2):
        for batch in loader:
            _check(batch, frames)
            kept.append((batch, batch["bev.masks"].clone()))
    assert all(torch.equal(b["bev.masks"], c) for b, c in kept)  # nothing written over
    segments = {_segment(b["bev.masks"]) for b, _ in kept}
    assert len(segments) == len(kept)  # every batch its own arena: the retired ones are never reused


@pytest.mark.parametrize("kind", ["loader-uniform", "plain"])
def test_a_batch_kept_is_never_written_over(root, kind):
    root, frames = root
    dd = DriveDataset(root, fields=FIELDS)
    loader = LOADERS[kind](dd, 2)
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
    # still run beside the new ones, each with a table of its own, and no batch held from the old is written over
    loader = dd.loader(4, num_workers=2, sampler="uniform", seed=4, persistent_workers=False)
    old = iter(loader)
    held = [next(old) for _ in range(2)]
    held_copy = [b["bev.masks"].clone() for b in held]
    for _ in range(2):
        for batch in loader:
            _check(batch, frames)
    for _ in range(3):
        _check(next(old), frames)
    assert all(torch.equal(b["bev.masks"], c) for b, c in zip(held, held_copy))
    del old


def test_workers_that_restart_every_epoch_and_a_one_worker_dataloader_read_the_stored_frames(root):
    root, frames = root
    dd = DriveDataset(root, fields=FIELDS)
    loader = dd.loader(4, num_workers=2, sampler="uniform", seed=3, persistent_workers=False)
    for _ in range(2):
        n = 0
        for batch in loader:
            _check(batch, frames)
            n += len(batch["step"])
        assert n == len(dd)
    plain = DataLoader(dd, batch_size=4, num_workers=1, collate_fn=drive_collate)
    assert sum(len(b["step"]) for b in plain if _check(b, frames) is None) == len(dd)
    with pytest.raises(ValueError, match="sampler must be one of"):
        dd.loader(4, sampler="random")
