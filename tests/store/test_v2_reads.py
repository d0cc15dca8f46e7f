"""Format v2 reads: every frame decoded into its place, in any row order, with damage still found frame by frame
(a stored frame's crc32c and its decoded size are checked before its bytes are used)."""
from __future__ import annotations

import struct

import crc32c
import numpy as np
import pytest
from numcodecs import Zstd

from datatools.store import open_dataset
from datatools.store.zarr import ZarrShardReaderV2, v2_reader
from datatools.store.zarr.v2_layout import BIG_FRAME_BYTES, EMPTY, build_outer, chunk_key, parse_index
from schemas import CorruptShardError
from helpers.store import assert_field_equal, episodes, small_schema, write


def _frames(eps):
    return [fr for ep in eps for fr in ep]


def test_rows_in_any_order_with_repeats_read_the_frames_written(tmp_path):
    root = tmp_path / "ds"
    schema = small_schema()
    eps = episodes(schema, 3, 6)
    write(root, schema, eps, max_shard_frames=10)
    flat = _frames(eps)
    ds = open_dataset(root)
    assert len(ds.shard_names) > 1
    rows = np.random.default_rng(0).permutation(len(flat))
    rows = np.concatenate([rows, rows[:5], rows[:1]])  # repeats, across shards
    got = ds.read_fields(schema.names, rows)
    half = ds.read_fields(schema.names, rows, keep_float16=True)
    for k, r in enumerate(rows):
        for spec in schema:
            assert_field_equal(spec, got[spec.name][k], flat[r][spec.name])
            if spec.codec == "f16":
                assert half[spec.name].dtype == np.float16
                assert np.array_equal(half[spec.name][k].astype(np.float32), got[spec.name][k])


def _outer_file(root, array, outer=0):
    """The outer chunk file of `array` in the dataset's one shard, and the array's plan."""
    (shard,) = open_dataset(root).shard_names
    path = root / "shards" / shard
    plan = ZarrShardReaderV2(path).plans[array]
    return path / array / chunk_key(plan, outer), plan


def _written_outer(tmp_path, n_episodes, n_frames, array):
    """A fresh one-shard dataset: (its root, its frames, the outer chunk file of `array`, the array's plan, the
    file's bytes, its index entries)."""
    root = tmp_path / "ds"
    schema = small_schema()
    eps = episodes(schema, n_episodes, n_frames)
    write(root, schema, eps)
    f, plan = _outer_file(root, array)
    data = f.read_bytes()
    return root, _frames(eps), f, plan, data, parse_index(data[-(16 * plan.outer_rows + 4):], plan.outer_rows, len(data))


def test_a_damaged_small_frame_fails_alone_after_its_outer_chunk_was_read(tmp_path):
    """A small field's outer chunk is read whole and kept; each frame's crc32c is still checked the first time
    that frame is read, so a damaged frame next to ones already read is refused, naming it."""
    root, flat, f, plan, data, idx = _written_outer(tmp_path, 2, 5, "speed")
    assert plan.level is None  # stored uncompressed: the path that keeps whole outer chunks
    data = bytearray(data)
    bad = 3
    off, nb = (int(x) for x in idx[bad])
    data[off] ^= 0x10
    f.write_bytes(bytes(data))
    ds = open_dataset(root)
    assert ds.read_fields(["speed"], [bad - 1])["speed"][0] == np.float32(flat[bad - 1]["speed"])
    with pytest.raises(CorruptShardError, match=rf"'speed' frame {bad} unreadable .*crc32c"):
        ds.read_fields(["speed"], [bad])
    with pytest.raises(CorruptShardError, match=rf"frame {bad} "):
        ds.read_fields(["speed", "lidar.points"], np.arange(len(flat)))
    ok = [r for r in range(len(flat)) if r != bad]
    got = ds.read_fields(["speed"], ok)["speed"]
    assert got.tolist() == [float(np.float32(flat[r]["speed"])) for r in ok]


def test_a_zstd_frame_of_the_wrong_size_is_refused_not_read_short(tmp_path):
    """A big frame decodes straight into the caller's array: one whose stored size is not the field's (a valid
    zstd frame under a valid crc32c) must raise, not leave the rest of the row as it was."""
    root, flat, f, plan, data, idx = _written_outer(tmp_path, 1, 4, "bev.masks")
    assert plan.level is not None and plan.frame_nbytes >= BIG_FRAME_BYTES  # decoded straight into its row
    chunks = [None if int(o) == EMPTY else data[int(o):int(o) + int(n)] for o, n in idx]
    bad = 2
    short = Zstd(level=3).encode(np.ones(7, np.uint8).tobytes())
    chunks[bad] = short + struct.pack("<I", crc32c.crc32c(short))
    f.write_bytes(build_outer(chunks, plan.outer_rows))
    ds = open_dataset(root)
    with pytest.raises(CorruptShardError, match=rf"frame {bad} unreadable .*decodes to 7 bytes"):
        ds.read_fields(["bev.masks"], [bad])
    got = ds.read_fields(["bev.masks"], [0, 1, 3])["bev.masks"]
    for k, r in enumerate([0, 1, 3]):
        assert np.array_equal(got[k], flat[r]["bev.masks"])


def test_the_small_chunks_a_process_keeps_stay_within_their_limit(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    schema = small_schema()
    eps = episodes(schema, 3, 6)
    write(root, schema, eps, max_shard_frames=8)
    flat = _frames(eps)
    monkeypatch.setattr(v2_reader, "_BLOCKS", v2_reader._Blocks(2048))
    ds = open_dataset(root)
    for _ in range(2):
        got = ds.read_fields(["speed", "step", "measurements", "rule_override"], np.arange(len(flat)))
        assert v2_reader._BLOCKS.bytes <= 2048 or len(v2_reader._BLOCKS.items) == 1
        assert got["step"].tolist() == [fr["step"] for fr in flat]
        assert np.array_equal(got["measurements"], np.stack([fr["measurements"] for fr in flat]))
    ds.close()
    assert v2_reader._BLOCKS.bytes == 0 and not v2_reader._BLOCKS.items  # a closed reader's chunks are let go
