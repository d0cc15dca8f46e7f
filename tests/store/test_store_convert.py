"""convert_dataset: Zarr <-> MCAP without loss (JPEG bytes copied, float16 kept), manifest kept."""
from __future__ import annotations

import numpy as np
import pytest

from datatools.store import convert_dataset, open_dataset, validate_dataset
from datatools.store.zarr import ZarrShardReader
from schemas import SchemaError
from helpers.store import MCAP_AVAILABLE, episodes, small_schema, write

needs_mcap = pytest.mark.skipif(not MCAP_AVAILABLE, reason="no MCAP module yet")


@pytest.fixture(scope="module")
def zarr_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("conv") / "zarr"
    schema = small_schema()
    write(root, schema, episodes(schema, 3, 5), max_shard_frames=8, teacher_sha256="c" * 64, fps=2.0,
          sim={"scenario": "synthetic"})
    return root


def test_zarr_to_zarr_copy_is_exact(zarr_root, tmp_path):
    rep = convert_dataset(zarr_root, tmp_path / "copy", "zarr", check=True)
    assert rep.checked and rep.shards == 2 and rep.episodes == 3
    src, dst = open_dataset(zarr_root), open_dataset(tmp_path / "copy")
    assert dst.manifest.teacher_sha256 == "c" * 64 and dst.manifest.sim == {"scenario": "synthetic"}
    assert src.shard_names == dst.shard_names, "shard ids are kept"
    a = ZarrShardReader(zarr_root / "shards" / src.shard_names[0])
    b = ZarrShardReader(tmp_path / "copy" / "shards" / dst.shard_names[0])
    assert a.read_encoded("camera.front.image") == b.read_encoded("camera.front.image")
    assert np.array_equal(a.array("teacher.cnn1")[:], b.array("teacher.cnn1")[:])
    assert b.array("teacher.cnn1").dtype == np.float16


@needs_mcap
def test_zarr_mcap_zarr_round_trip_is_lossless(zarr_root, tmp_path):
    m = convert_dataset(zarr_root, tmp_path / "mcap", "mcap", check=True)
    assert m.checked and m.frames == len(open_dataset(zarr_root))
    assert validate_dataset(tmp_path / "mcap").ok
    back = convert_dataset(tmp_path / "mcap", tmp_path / "back", "zarr", check=True)
    assert back.frames == m.frames
    src = open_dataset(zarr_root)
    ds = open_dataset(tmp_path / "back")
    assert ds.manifest.format == "zarr" and ds.manifest.teacher_sha256 == src.manifest.teacher_sha256
    for name in src.shard_names:
        a = ZarrShardReader(zarr_root / "shards" / name)
        b = ZarrShardReader(tmp_path / "back" / "shards" / name)
        assert a.read_encoded("camera.front.image") == b.read_encoded("camera.front.image")  # not re-encoded
        for field in ("teacher.cnn0", "bev.masks", "lidar.points", "episode_id", "action.final"):
            x, y = a.read_field(field), b.read_field(field)
            assert (x == y) if isinstance(x, list) else np.array_equal(x, y), field


def test_convert_refuses_a_used_destination(zarr_root, tmp_path):
    convert_dataset(zarr_root, tmp_path / "d", "zarr")
    with pytest.raises(SchemaError, match="already holds a dataset"):
        convert_dataset(zarr_root, tmp_path / "d", "zarr")
    with pytest.raises(SchemaError, match="cannot convert to 'hdf5'"):
        convert_dataset(zarr_root, tmp_path / "e", "hdf5")
