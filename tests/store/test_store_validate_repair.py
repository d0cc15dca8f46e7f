"""validate_dataset finds what is wrong; repair_dataset salvages what is whole and rebuilds the index."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import zarr

from datatools.store import finalize_dataset, open_dataset, repair_dataset, validate_dataset
from datatools.store.zarr import ZarrShardReader
from helpers.store import assert_field_equal, episodes, small_schema, write


@pytest.fixture()
def ds_root(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 3, 8)  # 8, 9, 10 frames in one shard
    write(tmp_path / "ds", schema, eps)
    return tmp_path / "ds", schema, eps


def flip_byte(path, offset=None):
    data = bytearray(path.read_bytes())
    data[len(data) // 2 if offset is None else offset] ^= 0x01
    path.write_bytes(bytes(data))


def test_clean_dataset_validates(ds_root):
    root, _, eps = ds_root
    rep = validate_dataset(root)
    assert rep.ok, rep.problems
    assert (rep.shards, rep.episodes, rep.frames) == (1, 3, sum(map(len, eps)))


def test_flipped_byte_in_a_chunk_is_found_and_repair_keeps_every_other_frame(ds_root):
    root, schema, eps = ds_root
    shard = next((root / "shards").iterdir())
    # one frame per inner chunk: frame 20 of the shard is frame 3 of the third episode (rows 17..26)
    r = ZarrShardReader(shard)
    assert r.chunk_rows("bev.masks") == 1
    off, nb = (int(x) for x in r._outer_index("bev.masks", 0)[20])
    flip_byte(shard / "bev.masks" / "c" / "0" / "0" / "0" / "0", off + nb // 2)
    rep = validate_dataset(root)
    assert not rep.ok
    assert any("bev.masks" in p and "rows 20;" in p for p in rep.problems), rep.problems
    fixed = repair_dataset(root)
    assert fixed.salvaged_episodes == 4 and fixed.quarantined == [shard.name]
    assert (root / "shards" / ".quarantine" / shard.name).is_dir(), "the damaged original is kept"
    after = validate_dataset(root)
    assert after.ok, after.problems
    assert any("quarantine" in w for w in after.warnings)
    ds = open_dataset(root)
    e0, e1, e2 = (ep[0]["episode_id"] for ep in eps)
    assert ds.episodes["episode_id"].to_pylist() == [e0, e1, e2, f"{e2}@4"]
    assert ds.episodes["num_frames"].to_pylist() == [8, 9, 3, 6] and len(ds) == 26
    assert ds.episodes["outcome"].to_pylist() == ["success", "success", "running", "success"]
    frame = ds.read_frame(len(eps[0]) + 3)
    for spec in schema:
        assert_field_equal(spec, frame[spec.name], eps[1][3][spec.name])
    frame = ds.read_frame(17 + 3)  # the frame after the lost one
    for spec in schema:
        if spec.name != "episode_id":
            assert_field_equal(spec, frame[spec.name], eps[2][4][spec.name])
    # running repair again finds nothing more to do
    again = repair_dataset(root)
    assert again.salvaged_episodes == 0 and not again.quarantined and "nothing to repair" in again.summary()


def test_nan_written_behind_the_writers_back_is_reported(ds_root):
    root, _, _ = ds_root
    shard = next((root / "shards").iterdir())
    arr = zarr.open_array(str(shard / "speed"), mode="r+")
    vals = arr[:]
    vals[4] = np.nan
    arr[:] = vals
    rep = validate_dataset(root)
    assert any("'speed' holds NaN/inf at row 4" in p for p in rep.problems), rep.problems
    assert validate_dataset(root, check_values=False).ok


def test_counts_index_temp_files_and_duplicates(ds_root):
    root, schema, eps = ds_root
    m = json.loads((root / "dataset.json").read_text())
    m["counts"]["frames"] += 1
    (root / "dataset.json").write_text(json.dumps(m))
    (root / ".tmp-index.parquet.abc").write_bytes(b"half")
    shard = sorted(p for p in (root / "shards").iterdir() if p.suffix in (".zarr", ".mcap"))[0]
    (root / "shards" / "notes.txt").write_text("hi")
    shutil.copytree(shard, root / "shards" / shard.name.replace(shard.name[11:19], "0000beef"))
    rep = validate_dataset(root)
    text = "\n".join(rep.problems)
    assert "counts.frames" in text and ".tmp-index.parquet.abc" in text
    assert f"episode {eps[0][0]['episode_id']!r} is split across shards" in text
    assert "index.parquet does not match the shards" in text
    assert any("notes.txt" in w for w in rep.warnings)
    (root / "index.parquet").unlink()
    assert any("index.parquet / episodes.parquet missing" in p for p in validate_dataset(root).problems)
    finalize_dataset(root)
    assert not any("counts" in p for p in validate_dataset(root).problems)


def test_repair_removes_empty_temp_shards(ds_root, tmp_path):
    root, schema, _ = ds_root
    from datatools.store.zarr import ZarrShardWriter
    ZarrShardWriter(root / "shards", "w00-000009-0000cafe.zarr", schema)  # created, never written, never committed
    assert any("interrupted write" in p for p in validate_dataset(root).problems)
    rep = repair_dataset(root)
    assert len(rep.removed) == 1 and not rep.quarantined and rep.salvaged_episodes == 0
    assert validate_dataset(root).ok


def test_datasets_from_before_shard_identities_keep_working(tmp_path):
    """A manifest without `dataset_id` and shards without the `dataset` attributes (written before shards
    carried their dataset's identity) validate, open and read as before; a writer extending such a dataset
    stamps its new shards with the schema hash only, which matches."""
    schema = small_schema()
    eps = episodes(schema, 2, 3)
    root = tmp_path / "ds"
    write(root, schema, eps)
    m = json.loads((root / "dataset.json").read_text())
    assert m.pop("dataset_id")
    (root / "dataset.json").write_text(json.dumps(m))
    for zj in (root / "shards").glob("*/zarr.json"):
        doc = json.loads(zj.read_text())
        assert doc["attributes"]["drivekit"].pop("dataset")["dataset_id"]
        zj.write_text(json.dumps(doc))
    rep = validate_dataset(root)
    assert rep.ok, rep.problems
    assert open_dataset(root).read_frame(0)["episode_id"] == eps[0][0]["episode_id"]
    write(root, schema, episodes(schema, 1, 2, seed=3, prefix="later"))
    ds = open_dataset(root)
    assert ds.manifest.dataset_id is None and ds.episodes.num_rows == 3
    assert validate_dataset(root).ok
