"""Shard writers and readers (Zarr; MCAP too once its module exists): round trips, aborts, verify, salvage."""
from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from datatools.store import FORMATS as REGISTRY
from datatools.store import EncodedImage, EpisodeMeta, EpisodeOutcome, new_shard_id, open_shard
from datatools.store.zarr_shard import ZarrShardReader, ZarrShardWriter, chunk_rows, salvage_zarr_shard
from schemas import CorruptShardError, FrameValueError, SchemaError, UnknownVersionError
from store_helpers import FORMATS, assert_field_equal, episodes, small_schema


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


def test_chunks_hold_several_frames_and_records_codec_bounds(tmp_path):
    schema = small_schema()
    assert chunk_rows(schema["bev.masks"]) >= 2  # 553 KB frames: several per ~2 MB chunk
    assert chunk_rows(schema["step"]) == 1024
    _, info = write_shard(tmp_path, schema, episodes(schema, 1, 4))
    g = zarr.open_group(str(tmp_path / info.shard_id), mode="r")
    # readable by plain zarr: arrays with a leading frame axis, crc32c last in every codec chain
    assert g["bev.masks"].shape == (4, 15, 192, 192)
    meta = json.loads((tmp_path / info.shard_id / "teacher.cnn0" / "zarr.json").read_text())
    assert meta["data_type"] == "float16" and meta["codecs"][-1]["name"] == "crc32c"
    assert meta["attributes"]["drivekit"]["lossy_tol"] == -1.0
    jpeg = json.loads((tmp_path / info.shard_id / "camera.front.image" / "zarr.json").read_text())
    assert jpeg["attributes"]["drivekit"]["lossy_tol"] == pytest.approx(4.0)
    assert jpeg["attributes"]["drivekit"]["jpeg_quality"] == 90


def test_abort_episode_restores_the_shard(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 2, 21)  # > one 16-frame chunk: the abort must reload a written chunk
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


def test_flipped_bit_is_caught_and_salvage_keeps_whole_episodes(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 3, 5)
    _, info = write_shard(tmp_path, schema, eps)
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
