"""Shard writers and readers (Zarr; MCAP too once its module exists): round trips, aborts, verify, salvage."""
from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from datatools.store import FORMATS as REGISTRY
from datatools.store import EncodedImage, EpisodeMeta, EpisodeOutcome, new_shard_id, open_shard
from datatools.store.zarr import ZarrShardReader, ZarrShardReaderV1, ZarrShardReaderV2, ZarrShardWriter, salvage_zarr_shard
from datatools.store.zarr.v1_writer import chunk_rows as v1_chunk_rows
from datatools.store.zarr.v2_layout import EMPTY, SMALL_OUTER_ROWS, chunk_key, parse_index
from schemas import CorruptShardError, FrameValueError, SchemaError, UnknownVersionError
from helpers.store import FORMATS, assert_field_equal, episodes, small_schema


def write_shard(shards_dir, schema, eps, fmt="zarr", commit=True, **opts):
    Writer = REGISTRY[fmt].writer
    w = Writer(shards_dir, new_shard_id(0, 0, fmt), schema, **opts)
    for ep in eps:
        w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "synthetic", int(ep[0]["seed"])))
        for fr in ep:
            w.write_frame(fr)
        w.end_episode(EpisodeOutcome("success", 1.0, len(ep)))
    return (w, w.commit()) if commit else (w, None)


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_field_round_trips(tmp_path, fmt):
    schema = small_schema()
    eps = episodes(schema, 2, 9)
    _, info = write_shard(tmp_path, schema, eps, fmt)
    assert info.num_frames == sum(map(len, eps)) and [e.meta.episode_id for e in info.episodes] == \
        [ep[0]["episode_id"] for ep in eps]
    assert not list(tmp_path.glob(".tmp-*")), "commit leaves no temp entry"
    r = open_shard(tmp_path / info.shard_id)
    assert r.verify() == []
    flat = [f for ep in eps for f in ep]
    for row in (0, 5, len(eps[0]), len(flat) - 1):
        got = r.read_frame(row)
        assert set(got) == set(schema.names)
        for spec in schema:
            assert_field_equal(spec, got[spec.name], flat[row][spec.name])
    # a whole column in one call equals the frames stacked
    steps = r.read_field("step")
    assert steps.tolist() == [int(f["step"]) for f in flat]
    ids = r.read_field("episode_id")
    assert ids == [f["episode_id"] for f in flat]


def test_png_cameras_are_lossless(tmp_path):
    schema = small_schema(camera_codec="png")
    eps = episodes(schema, 1, 3)
    _, info = write_shard(tmp_path, schema, eps)
    got = open_shard(tmp_path / info.shard_id).read_field("camera.front.image")
    assert np.array_equal(got, np.stack([f["camera.front.image"] for f in eps[0]]))


def test_strings_round_trip_exactly(tmp_path):
    schema = small_schema()
    ep = episodes(schema, 1, 3)[0]
    odd = "épisode/ü 東京 \t#1"
    for f in ep:
        f["episode_id"] = odd
    w = ZarrShardWriter(tmp_path, "w00-000000-0000abcd.zarr", schema)
    w.begin_episode(EpisodeMeta(odd, "s", 0))
    for f in ep:
        w.write_frame(f)
    w.end_episode(EpisodeOutcome("success", 1.0, 3))
    info = w.commit()
    r = ZarrShardReader(tmp_path / info.shard_id)
    assert r.read_field("episode_id") == [odd] * 3 and r.episodes[0].meta.episode_id == odd


def test_v2_arrays_use_core_types_and_one_frame_inner_chunks(tmp_path):
    schema = small_schema()
    _, info = write_shard(tmp_path, schema, episodes(schema, 1, 4))
    g = zarr.open_group(str(tmp_path / info.shard_id), mode="r")
    # readable by plain zarr: arrays with a leading frame axis
    assert g["bev.masks"].shape == (4, 15, 192, 192)
    core = {"bool", "int8", "int16", "int32", "int64", "uint8", "float16", "float32", "float64"}
    for name in g.array_keys():
        meta = json.loads((tmp_path / info.shard_id / name / "zarr.json").read_text())
        assert meta["data_type"] in core, name
        (codec,) = meta["codecs"]
        assert codec["name"] == "sharding_indexed", name
        cfg = codec["configuration"]
        assert cfg["chunk_shape"][0] == 1 and cfg["chunk_shape"][1:] == meta["shape"][1:], name
        assert cfg["codecs"][-1]["name"] == "crc32c" and cfg["index_codecs"][-1]["name"] == "crc32c", name
    meta = json.loads((tmp_path / info.shard_id / "teacher.cnn0" / "zarr.json").read_text())
    assert meta["data_type"] == "float16" and meta["attributes"]["drivekit"]["lossy_tol"] == -1.0
    jpeg = json.loads((tmp_path / info.shard_id / "camera.front.image" / "zarr.json").read_text())
    assert jpeg["attributes"]["drivekit"]["lossy_tol"] == pytest.approx(4.0)
    assert jpeg["attributes"]["drivekit"]["jpeg_quality"] == 90
    # an image row is its JPEG bytes, zero padded; `<field>.length` says how many
    n = int(g["camera.front.image.length"][1])
    assert g["camera.front.image"][1][:2].tobytes() == b"\xff\xd8" and not g["camera.front.image"][1][n:].any()
    assert g["episode_id"].dtype == np.int32 and g.attrs["drivekit"]["categories"]["episode_id"] == ["ep0-0"]


def test_v1_chunks_hold_several_frames(tmp_path):
    schema = small_schema()
    assert v1_chunk_rows(schema["bev.masks"]) >= 2  # 553 KB frames: several per ~2 MB chunk
    assert v1_chunk_rows(schema["step"]) == 1024
    _, info = write_shard(tmp_path, schema, episodes(schema, 1, 4), format_version=1)
    r = ZarrShardReader(tmp_path / info.shard_id)
    assert isinstance(r, ZarrShardReaderV1) and r.verify() == []
    assert r.chunk_rows("step") == 1024


def test_abort_episode_restores_the_shard(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 2, 60)  # 7 + 61 frames cross the first 64-frame outer chunk: the abort reloads it
    w = ZarrShardWriter(tmp_path, "w00-000000-0000abcd.zarr", schema)
    w.begin_episode(EpisodeMeta(eps[0][0]["episode_id"], "s", 0))
    for f in eps[0][:7]:
        w.write_frame(f)
    w.end_episode(EpisodeOutcome("success", 1.0, 7))
    w.begin_episode(EpisodeMeta("dropped", "s", 0))
    for f in eps[1]:
        w.write_frame(f)
    w.abort_episode()
    w.begin_episode(EpisodeMeta("second", "s", 0))
    for f in eps[0][7:]:
        w.write_frame(dict(f, episode_id="second"))
    w.end_episode(EpisodeOutcome("success", 1.0, len(eps[0]) - 7))
    info = w.commit()
    r = ZarrShardReader(tmp_path / info.shard_id)
    assert r.num_frames == len(eps[0]) and r.verify() == []
    for row in range(len(eps[0])):
        assert np.array_equal(r.read_frame(row)["bev.masks"], eps[0][row]["bev.masks"])


def test_writer_refuses_misuse(tmp_path):
    schema = small_schema()
    ep = episodes(schema, 1, 1)[0]
    w = ZarrShardWriter(tmp_path, "w00-000000-0000abcd.zarr", schema)
    with pytest.raises(SchemaError, match="outside an episode"):
        w.write_frame(ep[0])
    w.begin_episode(EpisodeMeta("a", "s", 0))
    with pytest.raises(SchemaError, match="still open"):
        w.commit()
    big = dict(ep[0], **{"teacher.cnn5": np.full((256, 2, 2), 1e6, np.float32)})
    with pytest.raises(FrameValueError, match="teacher.cnn5.*float16"):
        w.write_frame(big)
    assert w.num_frames == 0
    w.abort()
    assert not list(tmp_path.iterdir())


def test_encoded_images_are_stored_as_given(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 1, 2)
    _, info = write_shard(tmp_path / "a", schema, eps)
    r = ZarrShardReader(tmp_path / "a" / info.shard_id)
    enc = r.read_encoded("camera.front.image")
    assert all(isinstance(e, EncodedImage) and e.data[:2] == b"\xff\xd8" for e in enc)  # JPEG magic
    frames = [dict(f, **{"camera.front.image": e}) for f, e in zip(eps[0], enc)]
    _, info2 = write_shard(tmp_path / "b", schema, [frames])
    assert ZarrShardReader(tmp_path / "b" / info2.shard_id).read_encoded("camera.front.image") == enc


def _flip_inner_chunk(path, array: str, row: int, outer_rows: int):
    """Flip one byte inside the inner chunk holding `row` of an array (its outer chunk file)."""
    f = path / array / "c" / str(row // outer_rows)
    while f.is_dir():
        f = f / "0"
    data = bytearray(f.read_bytes())
    idx = parse_index(bytes(data[-(16 * outer_rows + 4):]), outer_rows, len(data))
    off, nb = (int(x) for x in idx[row % outer_rows])
    assert off != EMPTY
    data[off + nb // 2] ^= 0x10
    f.write_bytes(bytes(data))


def test_damaged_inner_chunk_loses_only_its_frame(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 3, 5)  # 5, 6, 7 frames
    _, info = write_shard(tmp_path, schema, eps)
    path = tmp_path / info.shard_id
    assert ZarrShardReader(path).verify() == []
    flat = [f for ep in eps for f in ep]
    bad_row = len(eps[0]) + 2  # frame 2 of the second episode
    _flip_inner_chunk(path, "speed", bad_row, SMALL_OUTER_ROWS)
    problems = ZarrShardReader(path).verify()
    assert len(problems) == 1 and "1 damaged frame(s)" in problems[0] and f"rows {bad_row};" in problems[0], problems
    with pytest.raises(CorruptShardError, match=f"speed.*frame {bad_row}"):
        ZarrShardReader(path).read_field("speed")
    # every other frame still reads, also of the damaged field
    r = ZarrShardReader(path)
    ok_rows = [i for i in range(len(flat)) if i != bad_row]
    assert r.read_field("speed", ok_rows).tolist() == [float(np.float32(flat[i]["speed"])) for i in ok_rows]
    info2 = salvage_zarr_shard(path, tmp_path, "w00-000001-0000abce.zarr", schema)
    got = {e.meta.episode_id: e for e in info2.episodes}
    e0, e1, e2 = (ep[0]["episode_id"] for ep in eps)
    # intact episodes whole; the damaged one as its intact runs, nothing filled in
    assert set(got) == {e0, e1, f"{e1}@3", e2}
    assert got[e0].num_frames == 5 and got[e2].num_frames == 7 and got[e2].outcome.outcome == "success"
    assert got[e1].num_frames == 2 and got[e1].outcome.outcome == "running"
    assert got[f"{e1}@3"].num_frames == 3 and got[f"{e1}@3"].outcome.outcome == "success"
    assert info2.num_frames == len(flat) - 1
    s = ZarrShardReader(tmp_path / info2.shard_id)
    assert s.verify() == []
    kept = [flat[i] for i in ok_rows]
    for row in range(s.num_frames):
        got_frame = s.read_frame(row)
        for spec in schema:
            if spec.name != "episode_id":
                assert_field_equal(spec, got_frame[spec.name], kept[row][spec.name])
    assert s.read_field("episode_id")[len(eps[0]) + 2:len(eps[0]) + 5] == [f"{e1}@3"] * 3


def test_damaged_big_field_frame_costs_that_frame(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 1, 6)
    _, info = write_shard(tmp_path, schema, eps)
    path = tmp_path / info.shard_id
    _flip_inner_chunk(path, "bev.masks", 5, 64)
    bad, _ = ZarrShardReaderV2(path).damaged_rows()
    assert list(bad) == [5]
    info2 = salvage_zarr_shard(path, tmp_path, "w00-000001-0000abce.zarr", schema)
    assert [(e.meta.episode_id, e.num_frames, e.outcome.outcome) for e in info2.episodes] == \
        [(eps[0][0]["episode_id"], 5, "running")]


def test_missing_inner_chunk_is_damage_not_fill(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 1, 4)
    _, info = write_shard(tmp_path, schema, eps)
    path = tmp_path / info.shard_id
    f = path / "speed" / "c" / "0"
    data = bytearray(f.read_bytes())
    R = SMALL_OUTER_ROWS
    idx = np.frombuffer(bytes(data[-(16 * R + 4):-4]), "<u8").reshape(R, 2).copy()
    idx[1] = EMPTY  # the index no longer lists frame 1
    import crc32c
    tail = idx.tobytes()
    f.write_bytes(bytes(data[:-(16 * R + 4)]) + tail + crc32c.crc32c(tail).to_bytes(4, "little"))
    problems = ZarrShardReader(path).verify()
    assert len(problems) == 1 and "missing" in problems[0]
    with pytest.raises(CorruptShardError, match="frame 1 missing"):
        ZarrShardReader(path).read_field("speed")


def test_v1_flipped_bit_is_caught_and_salvage_keeps_whole_episodes(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 3, 5)
    _, info = write_shard(tmp_path, schema, eps, format_version=1)
    path = tmp_path / info.shard_id
    assert ZarrShardReader(path).verify() == []
    chunk = path / "speed" / "c" / "0"  # one 1024-row chunk holds every frame's speed
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    problems = ZarrShardReader(path).verify()
    assert len(problems) == 1 and "speed" in problems[0] and "chunk 0" in problems[0]
    with pytest.raises(CorruptShardError, match="speed"):
        ZarrShardReader(path).read_field("speed")
    # the only speed chunk spans every episode: nothing whole can be salvaged
    assert salvage_zarr_shard(path, tmp_path, "w00-000001-0000abce.zarr", schema) is None


def test_salvage_of_interrupted_shard(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 3, 6)
    w, _ = write_shard(tmp_path, schema, eps[:2], commit=False)
    w.begin_episode(EpisodeMeta("unfinished", "s", 0))
    for f in eps[2]:
        w.write_frame(f)
    tmp = next(tmp_path.glob(".tmp-*"))
    with pytest.raises(CorruptShardError, match="never committed"):
        ZarrShardReader(tmp)
    info = salvage_zarr_shard(tmp, tmp_path, "w00-000001-0000abce.zarr", schema)
    assert [e.meta.episode_id for e in info.episodes] == [eps[0][0]["episode_id"], eps[1][0]["episode_id"]]
    r = ZarrShardReader(tmp_path / info.shard_id)
    assert r.verify() == [] and r.num_frames == len(eps[0]) + len(eps[1])
    assert np.array_equal(r.read_frame(len(eps[0]))["lidar.points"], eps[1][0]["lidar.points"])


def test_unknown_shard_version_and_non_shards_refused(tmp_path):
    schema = small_schema()
    _, info = write_shard(tmp_path, schema, episodes(schema, 1, 2))
    path = tmp_path / info.shard_id
    g = zarr.open_group(str(path), mode="r+")
    meta = dict(g.attrs["drivekit"])
    meta["shard_version"] = 42
    g.attrs["drivekit"] = meta
    with pytest.raises(UnknownVersionError, match="shard version 42"):
        ZarrShardReader(path)
    (tmp_path / "junk.zarr").mkdir()
    with pytest.raises(CorruptShardError, match="not a zarr shard"):
        open_shard(tmp_path / "junk.zarr")
