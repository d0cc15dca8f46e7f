"""Dataset format v2: outside readers, the v1 fixture, tables, statistics, damage at frame granularity."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pyarrow.compute as pc
import pytest
import zarr
from typer.testing import CliRunner

from cli.main import app
from datatools.store import (DatasetWriter, EpisodeMeta, EpisodeOutcome, filter_table, finalize_dataset, open_dataset,
                             repair_dataset, validate_dataset)
from datatools.store.migrate import migrate_dataset
from datatools.store.zarr import ZarrShardReaderV1, ZarrShardReaderV2
from datatools.store.zarr.v2_layout import EMPTY, SMALL_OUTER_ROWS, parse_index
from schemas import COMMANDS, FrameSchema, read_manifest
from helpers import ROOT
from helpers.store import assert_field_equal, episodes, small_schema, write

FIXTURE = ROOT / "tests" / "fixtures" / "v1_tiny"
OUTCOMES3 = [EpisodeOutcome("success", 1.0, 5), EpisodeOutcome("collision", 0.4, 12, collision_step=6),
             EpisodeOutcome("timeout", 0.7, 7, last_moving_step=2)]


@pytest.fixture(scope="module")
def v2_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("v2") / "ds"
    schema = small_schema()
    eps = episodes(schema, 3, 5)
    write(root, schema, eps, outcomes=OUTCOMES3, max_shard_frames=10)
    return root, schema, eps


def test_tensorstore_reads_every_array_as_zarr_python_does(v2_root):
    ts = pytest.importorskip("tensorstore")
    root, schema, eps = v2_root
    ds = open_dataset(root)
    n_arrays = 0
    for shard in ds.shard_names:
        path = root / "shards" / shard
        g = zarr.open_group(str(path), mode="r")
        names = sorted(g.array_keys())
        assert len(names) == len(list(schema)) + sum(1 for f in schema if f.codec in ("jpeg", "png"))
        for name in names:
            want = g[name][...]
            got = ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": str(path / name)}}).result()
            got = got.read().result()
            assert got.dtype == want.dtype and got.shape == want.shape, name
            assert np.array_equal(got, want), name
            n_arrays += 1
        # what an outside client does with an image row: slot[:length] is a JPEG any decoder reads
        slot = ts.open({"driver": "zarr3", "kvstore": {"driver": "file",
                                                       "path": str(path / "camera.front.image")}}).result()
        length = ts.open({"driver": "zarr3", "kvstore": {"driver": "file",
                                                         "path": str(path / "camera.front.image.length")}}).result()
        row = 1
        data = slot[row].read().result()[: int(length[row].read().result())]
        rgb = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.array_equal(rgb, ZarrShardReaderV2(path).read_field("camera.front.image", [row])[0])
        # strings: codes into the shard's categories
        codes = ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": str(path / "episode_id")}}).result()
        cats = g.attrs["drivekit"]["categories"]["episode_id"]
        assert [cats[c] for c in codes.read().result()] == ds.reader(shard).read_field("episode_id")
    assert n_arrays > 40


def test_v2_dataset_round_trips_and_validates(v2_root):
    root, schema, eps = v2_root
    ds = open_dataset(root)
    assert ds.manifest.version == 2 and validate_dataset(root).ok
    flat = [f for ep in eps for f in ep]
    vals = ds.read_fields(schema.names, np.arange(len(flat)))
    for spec in schema:
        for i in (0, 7, len(flat) - 1):
            assert_field_equal(spec, vals[spec.name][i], flat[i][spec.name])


def test_tables_are_labelled(v2_root):
    root, schema, eps = v2_root
    ds = open_dataset(root)
    idx, e = ds.index, ds.episodes
    assert idx.schema.field("t_ns").metadata[b"unit"] == b"ns"
    assert idx.schema.field("timestamp").metadata[b"unit"] == b"s"
    assert np.allclose(idx["timestamp"].to_numpy(), idx["t_ns"].to_numpy() / 1e9)
    assert idx["frame_index"].to_pylist() == idx["frame"].to_pylist()
    assert idx["episode_index"].to_pylist() == [k for k, ep in enumerate(eps) for _ in ep]
    assert e["episode_index"].to_pylist() == [0, 1, 2]
    cmd = idx["command"].combine_chunks()
    assert cmd.type.value_type == "string" and cmd.dictionary.to_pylist() == [COMMANDS[i] for i in range(len(COMMANDS))]
    assert cmd.indices.to_pylist() == [int(f["command"]) for ep in eps for f in ep]  # codes as stored
    assert e["outcome"].to_pylist() == ["success", "collision", "timeout"]
    assert e["collision_step"].to_pylist() == [None, 6, None]  # null, not -1, where there is none
    assert e["last_moving_step"].to_pylist() == [None, None, 2]
    assert filter_table(e, "outcome == 'collision'")["episode_id"].to_pylist() == [eps[1][0]["episode_id"]]
    got = filter_table(idx, "command == 'follow'").num_rows
    assert got == int(pc.sum(pc.equal(cmd.indices, 0)).as_py())
    # trimming reads the nulls as "none": the collision episode loses its tail, the others only as before
    assert len(ds.trimmed_rows(drop_before_collision=1)) < len(ds)


def test_stats_are_streamed_per_field(v2_root, tmp_path):
    root, schema, eps = v2_root
    st = read_manifest(root).stats["fields"]
    flat = [f for ep in eps for f in ep]
    speed = np.array([np.float32(f["speed"]) for f in flat], np.float64)
    assert st["speed"]["count"] == len(flat) and st["speed"]["per"] == "scalar"
    assert st["speed"]["mean"] == pytest.approx(speed.mean()) and st["speed"]["std"] == pytest.approx(speed.std())
    assert st["speed"]["min"] == pytest.approx(speed.min()) and st["speed"]["max"] == pytest.approx(speed.max())
    meas = np.stack([f["measurements"] for f in flat]).astype(np.float64)
    assert np.allclose(st["measurements"]["mean"], meas.mean(0)) and np.allclose(st["measurements"]["std"], meas.std(0))
    bev = np.stack([f["bev.masks"] for f in flat])
    assert np.allclose(st["bev.masks"]["occupancy"], (bev > 0).mean(axis=(0, 2, 3)))
    pts = [f["lidar.points"][: int(f["lidar.num_points"])] for f in flat]
    assert np.allclose(st["lidar.points"]["mean"], np.concatenate(pts).astype(np.float64).mean(0), atol=1e-5)
    assert st["camera.front.image"]["per"] == "channel" and len(st["camera.front.image"]["mean"]) == 3
    # index --rebuild recomputes them (and for a v1 dataset, which has none, adds them)
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    m = json.loads((copy / "dataset.json").read_text())
    m["stats"].pop("fields")
    (copy / "dataset.json").write_text(json.dumps(m))
    assert CliRunner().invoke(app, ["index", str(copy), "--rebuild"]).exit_code == 0
    assert read_manifest(copy).stats["fields"]["speed"] == pytest.approx(st["speed"])
    v1 = tmp_path / "v1"
    shutil.copytree(FIXTURE, v1)
    assert "fields" not in read_manifest(v1).stats
    assert CliRunner().invoke(app, ["index", str(v1), "--rebuild"]).exit_code == 0
    assert read_manifest(v1).stats["fields"]["speed"]["count"] == 15 and read_manifest(v1).version == 1


def _all_values(root):
    ds = open_dataset(root)
    return ds, ds.read_fields(ds.schema.names, np.arange(len(ds)))


def test_v1_fixture_reads_and_migrates_losslessly(tmp_path):
    assert read_manifest(FIXTURE).version == 1
    old, want = _all_values(FIXTURE)
    assert len(old) == 15 and old.episodes.num_rows == 3
    assert all(isinstance(old.reader(s), ZarrShardReaderV1) for s in old.shard_names)
    src = tmp_path / "v1"
    shutil.copytree(FIXTURE, src)
    out = tmp_path / "v2"
    r = CliRunner().invoke(app, ["migrate", str(src), "--out", str(out)])
    assert r.exit_code == 0 and "every frame compared equal" in r.output, r.output
    rep = validate_dataset(out)
    assert rep.ok, rep.problems
    new, got = _all_values(out)
    assert new.manifest.version == 2 and all(isinstance(new.reader(s), ZarrShardReaderV2) for s in new.shard_names)
    assert new.shard_names == old.shard_names
    for spec in old.schema:
        for a, b in zip(want[spec.name], got[spec.name]):
            if spec.dtype == "str":
                assert a == b
            else:
                assert np.asarray(a).dtype == np.asarray(b).dtype and np.array_equal(a, b), spec.name
    assert new.episodes["collision_step"].to_pylist() == [None, 3, None]  # v1's -1 became null
    assert [r.to_dict() for s in old.shard_names for r in old.reader(s).episodes] == \
        [r.to_dict() for s in new.shard_names for r in new.reader(s).episodes]
    assert "fields" in new.manifest.stats
    assert src.joinpath("dataset.json").read_bytes() == FIXTURE.joinpath("dataset.json").read_bytes()
    # in place: same result, the v1 shards gone, nothing left over
    r = CliRunner().invoke(app, ["migrate", str(src)])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in src.iterdir()) == ["dataset.json", "episodes.parquet", "index.parquet", "shards"]
    assert validate_dataset(src).ok and read_manifest(src).version == 2
    _, again = _all_values(src)
    assert all(np.array_equal(np.asarray(again[n][0]), np.asarray(got[n][0])) for n in old.schema.names
               if old.schema[n].dtype != "str")
    r = CliRunner().invoke(app, ["migrate", str(src)])
    assert r.exit_code == 0 and "nothing to migrate" in r.output


def test_interrupted_in_place_migration_is_finished_by_running_it_again(tmp_path):
    src = tmp_path / "v1"
    shutil.copytree(FIXTURE, src)
    migrate_dataset(src, out=src / ".migrate-v2")  # the checked copy, as an in-place run builds it
    (src / "shards").rename(src / ".migrate-v1-shards")  # ... and the first step of the swap
    rep = migrate_dataset(src)
    assert "finished an interrupted" in rep.summary()
    assert validate_dataset(src).ok and read_manifest(src).version == 2
    assert not (src / ".migrate-v1-shards").exists() and not (src / ".migrate-v2").exists()


def test_a_v1_dataset_is_extended_as_v1(tmp_path):
    root = tmp_path / "v1"
    shutil.copytree(FIXTURE, root)
    schema = FrameSchema.from_dict(read_manifest(root).schema)
    ep = episodes(schema, 1, 3, seed=9, prefix="more")[0]
    with DatasetWriter(root, schema) as w:
        w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "synthetic", 0))
        for f in ep:
            w.write_frame(f)
        w.end_episode(EpisodeOutcome("success", 1.0, 3))
    ds = open_dataset(root)
    assert ds.manifest.version == 1 and len(ds) == 18
    assert all(isinstance(ds.reader(s), ZarrShardReaderV1) for s in ds.shard_names)
    assert validate_dataset(root).ok


def test_damaged_inner_chunk_loses_only_its_frame_through_repair(tmp_path):
    """Issue 11 defect 5: one flipped byte in a `speed` chunk once cost every episode of the shard. Now the
    damaged inner chunk (one frame) costs that frame: every other frame of every field and every episode
    survives repair, the hit episode as its runs of intact frames."""
    root = tmp_path / "ds"
    schema = small_schema()
    eps = episodes(schema, 3, 5)
    write(root, schema, eps, outcomes=OUTCOMES3)
    ds = open_dataset(root)
    (shard,) = ds.shard_names
    f = root / "shards" / shard / "speed" / "c" / "0"
    data = bytearray(f.read_bytes())
    idx = parse_index(bytes(data[-(16 * SMALL_OUTER_ROWS + 4):]), SMALL_OUTER_ROWS, len(data))
    row = len(eps[0]) + 1
    off, nb = (int(x) for x in idx[row])
    assert off != EMPTY
    data[off + nb - 1] ^= 0x01
    f.write_bytes(bytes(data))
    rep = validate_dataset(root)
    assert not rep.ok and any("1 damaged frame(s)" in p for p in rep.problems), rep.problems
    repair_dataset(root)
    rep = validate_dataset(root)
    assert rep.ok, rep.problems
    after = open_dataset(root)
    assert len(after) == len(ds) - 1  # one frame lost, not the shard's every episode
    ids = after.episodes["episode_id"].to_pylist()
    e0, e1, e2 = (ep[0]["episode_id"] for ep in eps)
    assert set(ids) == {e0, e1, f"{e1}@2", e2}
    by_id = {r["episode_id"]: r for r in after.episodes.to_pylist()}
    assert by_id[e1]["num_frames"] == 1 and by_id[e1]["outcome"] == "running"
    assert by_id[f"{e1}@2"]["outcome"] == "collision" and by_id[e2]["num_frames"] == len(eps[2])
    flat = [fr for ep in eps for fr in ep]
    kept = [fr for i, fr in enumerate(flat) if i != row]
    got = after.read_fields(["speed", "lidar.points"], np.arange(len(after)))
    assert got["speed"].tolist() == [float(np.float32(fr["speed"])) for fr in kept]
    assert np.array_equal(got["lidar.points"], np.stack([fr["lidar.points"] for fr in kept]))
    every = after.read_fields(schema.names, np.arange(len(after)))  # cameras, BEV, taps: all intact
    for k, fr in enumerate(kept):
        for spec in schema:
            if spec.name != "episode_id":  # the run after the lost frame is `<id>@2` (checked above)
                assert_field_equal(spec, every[spec.name][k], fr[spec.name])
    assert (root / "shards" / ".quarantine" / shard).is_dir()  # the damaged original is kept aside
    assert finalize_dataset(root).counts["frames"] == len(kept)
