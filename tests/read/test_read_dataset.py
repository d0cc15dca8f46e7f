"""DriveDataset (history windows, pad masks, trimming) and ChunkBatchSampler, through a real DataLoader."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from datatools.read import ChunkBatchSampler, DriveDataset, UniformBatchSampler
from datatools.store import EpisodeOutcome, open_dataset
from schemas import SchemaError
from helpers.store import assert_field_equal, episodes, small_schema, write

FIELDS = ["episode_id", "step", "bev.masks", "teacher.cnn3", "lidar.points", "camera.front.image", "rule_override"]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("read") / "ds"
    schema = small_schema()
    eps = episodes(schema, 4, 18)  # 18, 19, 20, 18 frames
    outs = [EpisodeOutcome("success", 1.0, len(ep)) for ep in eps]
    outs[1] = EpisodeOutcome("collision", 0.3, len(eps[1]), collision_step=12)
    write(root, schema, eps, outcomes=outs, max_shard_frames=30)
    return root, eps


def by_key(eps):
    return {(f["episode_id"], int(f["step"])): f for ep in eps for f in ep}


def test_samples_match_the_frames(root):
    root, eps = root
    dd = DriveDataset(root, fields=FIELDS)
    frames = by_key(eps)
    assert len(dd) == sum(map(len, eps))
    s = dd[25]
    want = frames[(s["episode_id"], int(s["step"]))]
    assert isinstance(s["bev.masks"], torch.Tensor) and s["bev.masks"].dtype == torch.uint8
    assert torch.equal(s["bev.masks"], torch.from_numpy(want["bev.masks"]))
    assert s["teacher.cnn3"].dtype == torch.float32
    assert torch.allclose(s["teacher.cnn3"], torch.from_numpy(want["teacher.cnn3"]), rtol=2 ** -10, atol=1e-7)
    assert set(s) == set(FIELDS)
    b = dd.read_batch([3, 40, 7])  # rows 37.. belong to the third episode (18 + 19 frames before it)
    assert b["bev.masks"].shape == (3, 15, 192, 192) and b["step"].tolist() == [3, 3, 7]
    assert b["episode_id"] == [eps[0][0]["episode_id"], eps[2][0]["episode_id"], eps[0][0]["episode_id"]]
    assert torch.equal(b["bev.masks"][1], torch.from_numpy(eps[2][3]["bev.masks"]))
    f16 = DriveDataset(root, fields=["teacher.cnn3"], keep_float16=True)[25]["teacher.cnn3"]
    assert f16.dtype == torch.float16 and torch.equal(f16.float(), s["teacher.cnn3"])


def test_history_windows_pad_inside_the_episode(root):
    root, eps = root
    dd = DriveDataset(root, fields=["step", "episode_id", "lidar.points", "speed"],
                      history={"lidar.points": [-2, -1, 0], "step": [-1, 0, 1]})
    first_of_ep1 = len(eps[0])
    s = dd[first_of_ep1]  # the first frame of the second episode
    assert s["lidar.points"].shape == (3, 64, 5)
    assert s["lidar.points_is_pad"].tolist() == [True, True, False]
    assert s["step"].tolist() == [0, 0, 1] and s["step_is_pad"].tolist() == [True, False, False]
    # padding repeats the edge frame of the same episode, never the previous episode's last frame
    assert torch.equal(s["lidar.points"][0], s["lidar.points"][2])
    assert torch.equal(s["lidar.points"][2], torch.from_numpy(eps[1][0]["lidar.points"]))
    last = dd[first_of_ep1 - 1]
    assert last["step_is_pad"].tolist() == [False, False, True] and last["step"].tolist() == [16, 17, 17]
    mid = dd[first_of_ep1 + 5]
    assert torch.equal(mid["lidar.points"][0], torch.from_numpy(eps[1][3]["lidar.points"]))
    assert "speed_is_pad" not in mid
    batch = dd.read_batch([first_of_ep1, first_of_ep1 + 5])
    assert batch["lidar.points"].shape == (2, 3, 64, 5) and batch["lidar.points_is_pad"].shape == (2, 3)
    with pytest.raises(SchemaError, match="not among the loaded fields"):
        DriveDataset(root, fields=["step"], history={"speed": [0]})


def test_trimmed_dataset_drops_frames_before_the_collision(root):
    root, eps = root
    dd = DriveDataset(root, fields=["episode_id", "step"], trimmed=True)
    ids = [dd[i]["episode_id"] for i in range(len(dd))]
    assert ids.count(eps[1][0]["episode_id"]) == 2  # collision at step 12: frames 0, 1 remain
    assert len(dd) == len(open_dataset(root)) - (len(eps[1]) - 2)
    assert len(DriveDataset(root, fields=["step"], trimmed={"drop_before_collision": 0})) == len(dd) + 10


def test_chunk_batch_sampler_covers_every_sample_once_and_groups_chunks(root):
    root, _ = root
    dd = DriveDataset(root, fields=FIELDS)
    s = ChunkBatchSampler(dd, batch_size=8, seed=3)
    batches = list(s)
    flat = [i for b in batches for i in b]
    assert sorted(flat) == list(range(len(dd))) and all(len(b) == 8 for b in batches[:-1])
    ds = dd.ds
    blocks = [{(int(ds.shard_of[i]), int(ds.row[i]) // ds.block_rows(int(ds.shard_of[i]))) for i in b} for b in batches]
    assert max(map(len, blocks)) <= 2, "a batch of 8 touches at most its 1 block (+1 where a block ends)"
    s.set_epoch(1)
    assert list(s) != batches and sorted(i for b in s for i in b) == list(range(len(dd)))
    s.set_epoch(0)
    assert list(s) == batches, "deterministic per epoch"
    halves = [ChunkBatchSampler(dd, 8, seed=3, num_replicas=2, rank=r) for r in (0, 1)]
    assert sorted(i for h in halves for b in h for i in b) == list(range(len(dd)))


def test_chunk_batch_sampler_without_shuffle_reads_in_storage_order_and_cuts_exact_batches(root):
    root, _ = root
    dd = DriveDataset(root, fields=FIELDS)
    n = len(dd)
    ds = dd.ds
    storage = sorted(range(n), key=lambda i: (int(ds.shard_of[dd.anchors[i]]), int(ds.row[dd.anchors[i]])))
    plain = ChunkBatchSampler(dd, batch_size=5, shuffle=False, blocks_per_batch=1, seed=3)
    batches = list(plain)
    assert [i for b in batches for i in b] == storage  # one block at a time, in storage order
    assert [len(b) for b in batches] == [5] * (n // 5) + ([n % 5] if n % 5 else [])
    assert list(ChunkBatchSampler(dd, 5, shuffle=False, blocks_per_batch=1, seed=7)) == batches  # seed unused
    assert list(ChunkBatchSampler(dd, 5, shuffle=True, blocks_per_batch=1, seed=7)) != batches
    full = list(ChunkBatchSampler(dd, 5, shuffle=True, drop_last=True, seed=3))
    assert len(full) == n // 5 and all(len(b) == 5 for b in full)
    ones = list(ChunkBatchSampler(dd, 1, shuffle=False))  # batch_size 1 is a valid size
    assert ones == [[i] for i in storage]
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        ChunkBatchSampler(dd, 0)


def test_uniform_batch_sampler_draws_across_blocks_and_covers_every_sample_once(root):
    root, _ = root
    dd = DriveDataset(root, fields=FIELDS)
    s = UniformBatchSampler(dd, batch_size=8, seed=3)
    batches = list(s)
    assert sorted(i for b in batches for i in b) == list(range(len(dd)))
    assert all(len(b) == 8 for b in batches[:-1]) and all(b == sorted(b) for b in batches)
    ds = dd.ds
    blocks = [{(int(ds.shard_of[i]), int(ds.row[i]) // ds.block_rows(int(ds.shard_of[i]))) for i in b} for b in batches]
    assert max(map(len, blocks)) > 2, "uniform batches mix more blocks than ChunkBatchSampler's"
    s.set_epoch(1)
    assert list(s) != batches
    s.set_epoch(0)
    assert list(s) == batches, "deterministic per epoch"
    assert len(list(UniformBatchSampler(dd, 8, drop_last=True))) == len(dd) // 8
    halves = [list(UniformBatchSampler(dd, 8, seed=3, num_replicas=2, rank=r)) for r in (0, 1)]
    flat = [[i for b in h for i in b] for h in halves]
    assert not set(flat[0]) & set(flat[1]) and sorted(flat[0] + flat[1]) == list(range(len(dd)))


def test_dataloader_with_workers(root):
    root, eps = root
    frames = by_key(eps)
    dd = DriveDataset(root, fields=FIELDS, history={"teacher.cnn3": [-1, 0]})
    loader = DataLoader(dd, batch_sampler=ChunkBatchSampler(dd, 16, seed=0), num_workers=2)
    seen = 0
    for batch in loader:
        assert batch["bev.masks"].shape[1:] == (15, 192, 192) and batch["teacher.cnn3"].shape[1:3] == (2, 64)
        for k in range(len(batch["step"])):
            want = frames[(batch["episode_id"][k], int(batch["step"][k]))]
            assert torch.equal(batch["bev.masks"][k], torch.from_numpy(want["bev.masks"]))
            assert batch["rule_override"][k].item() == bool(want["rule_override"])
        seen += len(batch["step"])
    assert seen == len(dd)


def test_loader_with_drive_collate_gives_the_same_batches(root):
    root, eps = root
    frames = by_key(eps)
    dd = DriveDataset(root, fields=["episode_id", "step", "bev.masks", "teacher.cnn3"], history={"step": [-1, 0]})
    seen = set()
    for batch in dd.loader(8, num_workers=2, seed=4):
        assert isinstance(batch["bev.masks"], torch.Tensor) and batch["step"].shape[1:] == (2,)
        assert batch["step_is_pad"].dtype == torch.bool
        for k, ep_id in enumerate(batch["episode_id"]):
            step = int(batch["step"][k][1])
            assert torch.equal(batch["bev.masks"][k], torch.from_numpy(frames[(ep_id, step)]["bev.masks"]))
            assert int(batch["step"][k][0]) == max(step - 1, 0)
            seen.add((ep_id, step))
    assert len(seen) == len(dd)
    # a batch asked out of storage order comes back in the order asked, either way it is collated
    b = dd.read_batch([30, 2, 17])
    assert [int(s[1]) for s in b["step"]] == [30 - 18, 2, 17]


def _open_files_under(root) -> int:
    n = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            n += os.readlink(f"/proc/self/fd/{fd}").startswith(str(root))
        except OSError:
            pass
    return n


def test_uniform_random_reads_return_the_stored_frames_within_the_open_file_cap(tmp_path, monkeypatch):
    """One-sample reads (RandomSampler's pattern) keep outer chunk files open between reads; they must
    return what was written, read alike one at a time, batched across shards (chunk loads on threads) and
    in DataLoader workers, and never hold more descriptors than the cap."""
    import cv2

    from datatools.store.zarr import v2_reader
    monkeypatch.setattr(v2_reader._OPEN_FILES, "limit", 5)
    schema = small_schema()
    eps = episodes(schema, 3, 9)  # 9, 10, 11 frames, a shard each
    root = tmp_path / "ds"
    write(root, schema, eps, max_shard_frames=9)
    ds = open_dataset(root)
    assert len(ds.shard_names) == 3
    frames = by_key(eps)
    names = schema.names

    def stored_image(row: int, field: str) -> np.ndarray:  # zarr-python reads the slot, cv2 decodes it
        r = ds.reader(int(ds.shard_of[row]))
        i = int(ds.row[row])
        n = int(r.array(field + ".length")[i])
        bgr = cv2.imdecode(np.asarray(r.array(field)[i][:n]), cv2.IMREAD_COLOR)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def check(sample: dict, row: int) -> None:
        want = frames[(sample["episode_id"], int(sample["step"]))]
        for spec in schema:
            got = sample[spec.name]
            got = got if isinstance(got, str) else np.asarray(got)
            if spec.codec == "jpeg":
                assert np.array_equal(got, stored_image(row, spec.name)), spec.name
            assert_field_equal(spec, got, want[spec.name])

    dd = DriveDataset(root)
    order = np.random.default_rng(0).permutation(len(dd))
    for row in order:
        check({k: v[0] for k, v in dd.read_batch([int(row)]).items()}, int(row))
        assert _open_files_under(root) <= 5
    batch = dd.read_batch(order[:16].tolist())  # rows of every shard in one read: loads run on threads
    for k, row in enumerate(order[:16]):
        check({n: batch[n][k] for n in names}, int(row))
    assert _open_files_under(root) <= 5
    loader = DataLoader(dd, batch_size=4, sampler=torch.utils.data.RandomSampler(dd), num_workers=2)
    seen = 0
    for b in loader:
        for k in range(len(b["step"])):
            s = {n: b[n][k] for n in names}
            check(s, int(np.flatnonzero((ds.index["episode_id"].to_numpy(zero_copy_only=False) == s["episode_id"])
                                        & (ds.frame == int(s["step"])))[0]))
            seen += 1
    assert seen == len(dd)


@pytest.mark.parametrize("collate", ["drive_collate", "default"])
def test_uniform_batches_from_workers_arrive_in_a_few_shared_segments(root, collate):
    """A uniform batch asks rows out of storage order; the worker puts them in the batch's order inside its
    shared-memory arena, so the main process maps a segment or two per batch instead of one file per field
    (the cost that made uniform reads half as fast as chunk batches). The values are the stored frames.
    A plain DataLoader without a collate_fn does the same: torch's default_collate knows the read's samples."""
    root, eps = root
    frames = by_key(eps)
    fields = ["episode_id", "step", "bev.masks", "teacher.cnn3", "lidar.points", "rule_override", "speed"]
    dd = DriveDataset(root, fields=fields, history={"speed": [-1, 0]})
    from datatools.read import drive_collate
    kw = {"collate_fn": drive_collate} if collate == "drive_collate" else {}
    loader = DataLoader(dd, batch_size=8, sampler=torch.utils.data.RandomSampler(dd, generator=torch.Generator().manual_seed(3)),
                        num_workers=1, **kw)
    seen = 0
    for batch in loader:
        tensors = [v for k, v in batch.items() if isinstance(v, torch.Tensor) and not k.endswith("_is_pad")]
        assert len(tensors) == len(fields) - 1
        assert len({t.untyped_storage().data_ptr() for t in tensors}) == 1  # one arena, made at the batch size
        assert all(t.is_shared() for t in tensors)
        for k, ep_id in enumerate(batch["episode_id"]):
            want = frames[(ep_id, int(batch["step"][k]))]
            assert torch.equal(batch["bev.masks"][k], torch.from_numpy(want["bev.masks"]))
            assert batch["rule_override"][k].item() == bool(want["rule_override"])
            assert float(batch["speed"][k][1]) == pytest.approx(float(want["speed"]))
        seen += len(batch["step"])
    assert seen == len(dd)


def test_default_collate_of_samples_a_user_gathers_is_the_batched_read(root):
    """Samples taken one by one (dataset[i]) and collated by torch's default_collate, in or out of a
    list, give what one batched read of the same rows gives; a dict that is not a sample collates as before."""
    from torch.utils.data import default_collate

    root, _ = root
    dd = DriveDataset(root, fields=["episode_id", "step", "bev.masks", "speed"], history={"speed": [-1, 0]})
    rows = [5, 1, 30, 2]
    want = dd.read_batch(rows)
    for got in (default_collate([dd[i] for i in rows]), default_collate(dd.__getitems__(rows))):
        assert list(got) == list(want) and got["episode_id"] == want["episode_id"]
        for k, v in want.items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(got[k], v), k
    assert isinstance(dd[3], dict)
    plain = default_collate([{"a": torch.ones(2)}, {"a": torch.zeros(2)}])
    assert type(plain) is dict and plain["a"].shape == (2, 2)


def test_uniform_batch_sampler_without_shuffle_and_drop_last_of_both_samplers(root):
    root, _ = root
    dd = DriveDataset(root, fields=FIELDS)
    n = len(dd)
    bs = next(b for b in range(3, n) if n % b)  # a batch size that leaves a partial last batch
    plain = list(UniformBatchSampler(dd, bs, shuffle=False))
    assert plain == [list(range(i, min(i + bs, n))) for i in range(0, n, bs)]  # index order, last one partial
    for cls in (UniformBatchSampler, ChunkBatchSampler):
        kept = list(cls(dd, bs, shuffle=False, drop_last=True))
        assert len(kept) == n // bs and all(len(b) == bs for b in kept), cls.__name__
        assert sum(map(len, cls(dd, bs, shuffle=False))) == n, cls.__name__  # without drop_last nothing is lost
