"""MCAP shards: real .mcap files on disk, synthetic frames, the plain mcap reader as an outside witness."""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap_protobuf.decoder import DecoderFactory

from datatools.store.base import EncodedImage, EpisodeMeta, EpisodeOutcome
from datatools.store.mcap import (McapShardWriter, RowIndexError, ShardStateError, open_mcap_shard,
                                  salvage_mcap_shard)
from schemas import CameraConfig, CorruptShardError, FrameSchema, FrameSchemaConfig, FrameValueError, SchemaError
from schemas.proto import TENSOR_FIELDS
from schemas.synthetic import synthetic_episode

from helpers import ROOT


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


SMALL = FrameSchemaConfig(cameras=(CameraConfig("front", 64, 48), CameraConfig("back", 64, 48)), lidar_max_points=256)


def make_episodes(schema, n_episodes=3, n_frames=6):
    return [synthetic_episode(schema, f"ep{k}", n_frames, seed=10 + k) for k in range(n_episodes)]


def write_shard(shards_dir, schema, episodes, shard_id="w00-000000.mcap", ends=None, **opts):
    """Write `episodes` into one shard; `ends` collects the file size right after each end_episode."""
    w = McapShardWriter(shards_dir, shard_id, schema, **opts)
    for k, ep in enumerate(episodes):
        w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "synthetic", 10 + k, policy="test", worker=0))
        for fr in ep:
            w.write_frame(fr)
        w.end_episode(EpisodeOutcome("success", 1.0, len(ep), extras={"k": k}))
        if ends is not None:
            ends.append(w.nbytes)
    return w.commit()


def assert_field_matches(schema, name, got, want):
    spec = schema[name]
    if spec.dtype == "str":
        assert list(got) == list(want), name
        return
    want = np.stack(want)
    assert got.shape == want.shape and got.dtype == spec.np_dtype, name
    if spec.codec == "jpeg":
        err = np.abs(got.astype(np.int16) - want).mean()
        assert err <= spec.lossy_tol, f"{name}: jpeg mean abs error {err}"
    elif spec.codec == "f16":
        assert np.array_equal(got, want.astype(np.float16).astype(spec.np_dtype)), name
    else:
        assert np.array_equal(got, want), name


def assert_frames_match(schema, reader, frames, rows=None):
    rows = np.arange(len(frames)) if rows is None else rows
    for name in schema.names:
        assert_field_matches(schema, name, reader.read_field(name, rows), [f[name] for f in frames])


@pytest.fixture(scope="module")
def small_schema():
    return FrameSchema(SMALL)


@pytest.fixture(scope="module")
def small_shard(tmp_path_factory, small_schema):
    d = tmp_path_factory.mktemp("shards")
    episodes = make_episodes(small_schema)
    ends: list[int] = []
    info = write_shard(d, small_schema, episodes, ends=ends, chunk_size=64 << 10)
    return d / info.shard_id, info, episodes, ends


# ---------------------------------------------------------------------------------------------- round trip
def test_every_field_round_trips(small_schema, small_shard):
    path, info, episodes, _ = small_shard
    frames = [f for ep in episodes for f in ep]
    with open_mcap_shard(path) as r:
        assert r.num_frames == info.num_frames == len(frames)
        assert [e.to_dict() for e in r.episodes] == [e.to_dict() for e in info.episodes]
        assert [(e.start_row, e.num_frames) for e in r.episodes] == [(0, 6), (6, 6), (12, 6)]
        assert r.episodes[2].outcome.extras == {"k": 2}
        assert_frames_match(small_schema, r, frames)
        # a row subset in any order, a slice, one frame, and the frame iterator give the same values
        assert_frames_match(small_schema, r, [frames[i] for i in (13, 2, 7)], np.array([13, 2, 7]))
        assert r.read_field("step", slice(6, 12)).tolist() == list(range(6))
        one = r.read_frame(8)
        assert set(one) == set(small_schema.names)
        assert np.array_equal(one["bev.masks"], frames[8]["bev.masks"]) and one["episode_id"] == "ep1"
        for got, want in zip(r.iter_frames(block=4), frames):
            assert np.array_equal(got["lidar.points"], want["lidar.points"])
            assert got["t_ns"] == want["t_ns"] and got["rule_override"] == want["rule_override"]
        assert r.verify() == []


def test_default_schema_round_trips(tmp_path):
    schema = FrameSchema()
    episodes = make_episodes(schema, n_episodes=1, n_frames=3)
    info = write_shard(tmp_path, schema, episodes)
    with open_mcap_shard(tmp_path / info.shard_id, schema) as r:
        assert_frames_match(schema, r, episodes[0])
        assert r.verify() == []
    # compressed well below the raw arrays (BEV masks and post-ReLU features are mostly zeros)
    raw = sum(np.asarray(v).nbytes for k, v in episodes[0][0].items() if k != "episode_id")
    assert info.nbytes / 3 < 0.4 * raw


def test_png_raw_features_and_optional_depth(tmp_path):
    schema = FrameSchema(SMALL.with_(camera_codec="png", feature_codec="raw", camera_depth=True,
                                     taps=("cnn4", "latent")))
    frames = make_episodes(schema, n_episodes=1, n_frames=4)[0]
    for f in frames[::2]:
        del f["camera.front.depth"]  # optional: absent on some frames
    info = write_shard(tmp_path, schema, [frames])
    with open_mcap_shard(tmp_path / info.shard_id) as r:
        for name in ("camera.front.image", "teacher.cnn4", "teacher.latent", "camera.back.depth"):
            assert_field_matches(schema, name, r.read_field(name), [f[name] for f in frames])  # bit-exact
        depth = r.read_field("camera.front.depth")
        assert not depth[0].any() and np.array_equal(depth[1], frames[1]["camera.front.depth"])
        assert "camera.front.depth" not in r.read_frame(0) and "camera.front.depth" in r.read_frame(1)
        assert r.verify() == []


def test_encoded_images_are_copied_byte_for_byte(tmp_path, small_schema, small_shard):
    path = small_shard[0]
    with open_mcap_shard(path) as src:
        enc = src.read_encoded("camera.front.image", [0, 1])
        assert all(isinstance(e, EncodedImage) and e.codec == "jpeg" for e in enc)
        frames = [src.read_frame(i, encoded=True) for i in (0, 1)]
    info = write_shard(tmp_path, small_schema, [frames], shard_id="copy.mcap")
    with open_mcap_shard(tmp_path / info.shard_id) as dst:
        assert [e.data for e in dst.read_encoded("camera.front.image")] == [e.data for e in enc]
        assert np.array_equal(dst.read_field("teacher.cnn0"), np.stack([f["teacher.cnn0"] for f in frames]))


# ---------------------------------------------------------------------------------------------- atomic commit
def test_commit_is_atomic_and_abort_leaves_nothing(tmp_path, small_schema):
    ep = make_episodes(small_schema, n_episodes=1, n_frames=3)[0]
    w = McapShardWriter(tmp_path, "w01-000001.mcap", small_schema)
    w.begin_episode(EpisodeMeta("ep0", "synthetic", 0))
    for f in ep:
        w.write_frame(f)
    w.end_episode(EpisodeOutcome("success", 1.0, 3))
    names = os.listdir(tmp_path)
    assert len(names) == 1 and re.fullmatch(r"\.tmp-[0-9a-f]+-w01-000001\.mcap", names[0])
    with pytest.raises(CorruptShardError, match="no footer"):
        open_mcap_shard(tmp_path / names[0])
    info = w.commit()
    assert os.listdir(tmp_path) == ["w01-000001.mcap"] and info.nbytes == (tmp_path / info.shard_id).stat().st_size

    w2 = McapShardWriter(tmp_path, "w01-000002.mcap", small_schema)
    w2.begin_episode(EpisodeMeta("ep0", "synthetic", 0))
    w2.write_frame(ep[0])
    w2.abort()
    assert os.listdir(tmp_path) == ["w01-000001.mcap"]


def test_aborted_episode_is_not_in_the_committed_shard(tmp_path, small_schema):
    episodes = make_episodes(small_schema, n_episodes=3, n_frames=4)
    w = McapShardWriter(tmp_path, "a.mcap", small_schema, chunk_size=32 << 10)
    for k, ep in enumerate(episodes):
        w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "synthetic", k))
        for f in ep:
            w.write_frame(f)
        if k == 1:
            w.abort_episode()
        else:
            w.end_episode(EpisodeOutcome("collision", 0.5, 4))
    assert [e.meta.episode_id for e in w.episodes] == ["ep0", "ep2"] and w.num_frames == 8
    info = w.commit()
    assert os.listdir(tmp_path) == ["a.mcap"]
    assert [(e.meta.episode_id, e.start_row) for e in info.episodes] == [("ep0", 0), ("ep2", 4)]
    with open(tmp_path / "a.mcap", "rb") as f:  # the plain reader sees no message of ep1
        docs = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/frame"])]
        f.seek(0)
        n_images = sum(1 for _ in make_reader(f).iter_messages(topics=["/camera/front/image"]))
    assert [d["episode_id"] for d in docs] == ["ep0"] * 4 + ["ep2"] * 4 and n_images == 8
    with open_mcap_shard(tmp_path / "a.mcap") as r:
        assert_frames_match(small_schema, r, episodes[0] + episodes[2])
        assert r.verify() == []


# ---------------------------------------------------------------------------------------------- salvage
def test_truncated_file_salvage_keeps_exactly_the_complete_episodes(tmp_path, small_schema, small_shard):
    path, info, episodes, ends = small_shard
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    cuts = [20, ends[0] - 1, ends[0], (ends[0] + ends[1]) // 2, ends[1] + 3, ends[2], len(data) - 30]
    for cut in cuts:
        bad = tmp_path / f"cut-{cut}.mcap"
        bad.write_bytes(data[:cut])
        with pytest.raises(CorruptShardError) as e:
            open_mcap_shard(bad)
        assert "\n" not in str(e.value)
        out = tmp_path / f"out-{cut}"
        out.mkdir()
        got = salvage_mcap_shard(bad, out, "salvaged.mcap", small_schema)
        keep = [k for k, end in enumerate(ends) if end <= cut]
        if not keep:
            assert got is None and os.listdir(out) == []
            continue
        assert [e.meta.episode_id for e in got.episodes] == [f"ep{k}" for k in keep], cut
        with open_mcap_shard(out / "salvaged.mcap") as r:
            assert r.verify() == []
            assert_frames_match(small_schema, r, [f for k in keep for f in episodes[k]])
            assert r.episodes[0].outcome.extras == {"k": keep[0]}
        assert bad.read_bytes() == data[:cut]  # the source is only read
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest


def test_salvage_of_a_killed_writers_temp_file(tmp_path, small_schema):
    script = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        from datatools.store.base import EpisodeMeta, EpisodeOutcome
        from datatools.store.mcap import McapShardWriter
        from schemas import FrameSchema, FrameSchemaConfig, CameraConfig
        from schemas.synthetic import synthetic_episode
        schema = FrameSchema(FrameSchemaConfig(cameras=(CameraConfig("front", 64, 48), CameraConfig("back", 64, 48)),
                                               lidar_max_points=256))
        w = McapShardWriter(Path({str(tmp_path)!r}), "w03-000007.mcap", schema, chunk_size=16 << 10)
        for k in range(3):
            w.begin_episode(EpisodeMeta(f"ep{{k}}", "synthetic", 10 + k))
            for f in synthetic_episode(schema, f"ep{{k}}", 6, seed=10 + k):
                w.write_frame(f)
            if k < 2:
                w.end_episode(EpisodeOutcome("success", 1.0, 6))
        os.kill(os.getpid(), signal.SIGKILL)  # mid-episode, no commit
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    (tmp_file,) = os.listdir(tmp_path)
    assert tmp_file.startswith(".tmp-") and tmp_file.endswith("-w03-000007.mcap")
    out = tmp_path / "repaired"
    out.mkdir()
    info = salvage_mcap_shard(tmp_path / tmp_file, out, "w03-000007.mcap", None)
    assert [e.meta.episode_id for e in info.episodes] == ["ep0", "ep1"] and info.num_frames == 12
    with open_mcap_shard(out / "w03-000007.mcap") as r:
        want = [f for k in range(2) for f in synthetic_episode(small_schema, f"ep{k}", 6, seed=10 + k)]
        assert_frames_match(small_schema, r, want)


# ---------------------------------------------------------------------------------------------- corruption
def chunk_offsets(path):
    with open(path, "rb") as f:
        return [(c.chunk_start_offset, c.chunk_length) for c in make_reader(f).get_summary().chunk_indexes]


def test_garbled_chunk_is_reported_and_salvage_drops_its_episode(tmp_path, small_schema, small_shard):
    path, _, episodes, ends = small_shard
    data = bytearray(path.read_bytes())
    start, length = next((s, n) for s, n in chunk_offsets(path) if ends[0] < s < ends[1])  # a chunk of ep1
    mid = start + length // 2
    data[mid:mid + 8] = bytes(b ^ 0x5A for b in data[mid:mid + 8])
    bad = tmp_path / "garbled.mcap"
    bad.write_bytes(bytes(data))
    with open_mcap_shard(bad) as r:  # the summary is intact, so it opens
        problems = r.verify()
        assert problems and any("chunk" in p for p in problems) and all("\n" not in p for p in problems)
        assert np.array_equal(r.read_field("speed", [0, 17]), [episodes[0][0]["speed"], episodes[2][5]["speed"]])
        errors = []
        for name in small_schema.names:  # whichever fields live in the garbled chunk fail, with one line
            try:
                r.read_field(name)
            except CorruptShardError as e:
                errors.append(str(e))
        assert errors and all("\n" not in e and bad.name in e for e in errors)
        assert len(errors) < len(small_schema.names)
    out = tmp_path / "out"
    out.mkdir()
    info = salvage_mcap_shard(bad, out, "s.mcap", small_schema)
    assert [e.meta.episode_id for e in info.episodes] == ["ep0", "ep2"]


def test_garbled_summary_or_bad_file_raises_one_line(tmp_path, small_shard):
    path = small_shard[0]
    data = bytearray(path.read_bytes())
    data[-200] ^= 0xFF  # inside the summary section
    cases = {"summary.mcap": bytes(data), "empty.mcap": b"", "text.mcap": b"hello, this is not an mcap file at all"}
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CorruptShardError) as e:
            open_mcap_shard(tmp_path / name)
        assert "\n" not in str(e.value) and name in str(e.value)


# ---------------------------------------------------------------------------------------------- outside readers
def test_plain_mcap_reader_sees_foxglove_schemas(small_schema, small_shard):
    path, info, episodes, _ = small_shard
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        schemas_of = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        assert schemas_of["/camera/front/image"] == "foxglove.CompressedImage"
        assert schemas_of["/camera/back/calibration"] == "foxglove.CameraCalibration"
        assert schemas_of["/lidar/points"] == "foxglove.PointCloud"
        assert schemas_of["/bev"] == "foxglove.Grid"
        assert schemas_of["/tf/ego"] == schemas_of["/tf/camera/front"] == "foxglove.FrameTransform"
        assert schemas_of["/teacher/cnn0"] == "drivekit.Tensor"
        assert schemas_of["/frame"] == "drivekit.Frame" and summary.channels[1].message_encoding == "json"
        assert {m.name for m in reader.iter_metadata()} >= {"drivekit.shard", "drivekit.episode", "drivekit.episodes"}
        seen = {}
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            seen.setdefault(channel.topic, []).append((message.sequence, message.log_time, decoded))
    frames = [f for ep in episodes for f in ep]
    assert all(len(v) == len(frames) for v in seen.values())
    images = seen["/camera/front/image"]
    assert [s for s, _, _ in images] == list(range(len(frames)))  # sequence = row
    assert all(b[1] > a[1] for a, b in zip(images, images[1:]))  # log time grows with the row
    img = images[9][2]
    assert img.format == "jpeg" and img.frame_id == f"{frames[9]['episode_id']}/camera_front"  # episode-scoped
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.abs(rgb.astype(int) - frames[9]["camera.front.image"]).mean() <= small_schema["camera.front.image"].lossy_tol
    cloud = seen["/lidar/points"][3][2]
    assert [fl.name for fl in cloud.fields] == ["x", "y", "z", "intensity", "ring"] and cloud.point_stride == 20
    assert len(cloud.data) == 20 * int(frames[3]["lidar.num_points"])
    calib = seen["/camera/front/calibration"][0][2]
    assert calib.distortion_model == "plumb_bob" and np.allclose(np.reshape(calib.K, (3, 3)),
                                                                 frames[0]["camera.front.intrinsics"])
    record = seen["/frame"][7][2]
    assert record["row"] == 7 and record["action"]["final"] == frames[7]["action.final"].tolist()
    tensor = seen["/teacher/cnn1"][0][2]
    assert tensor.dtype == "float16" and tuple(tensor.shape) == small_schema["teacher.cnn1"].shape


def test_bev_grid_pose_puts_each_cell_where_it_is_around_the_ego(small_schema, small_shard):
    path, _, episodes, _ = small_shard
    with open(path, "rb") as f:
        _, _, _, grid = next(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/bev"]))
    lay = small_schema.layout
    assert grid.frame_id == "ep0/ego" and math.isclose(grid.cell_size.x, 1 / lay.px_per_m)
    assert [fl.name for fl in grid.fields] == lay.channel_names and grid.column_count == lay.size_px
    yaw = 2 * math.atan2(grid.pose.orientation.z, grid.pose.orientation.w)
    cells = np.frombuffer(grid.data, np.uint8).reshape(lay.size_px, lay.size_px, lay.num_channels)

    def ego_xy(i, j):  # centre of grid cell (row i, column j) in the ego frame
        gx, gy = (j + 0.5) * grid.cell_size.x, (i + 0.5) * grid.cell_size.y
        return (grid.pose.position.x + gx * math.cos(yaw) - gy * math.sin(yaw),
                grid.pose.position.y + gx * math.sin(yaw) + gy * math.cos(yaw))

    # the raster's pixel row r, column c lies (size - ego_from_bottom - r) px ahead and (size/2 - c) px left
    masks = episodes[0][0]["bev.masks"]
    for r, c in [(0, 0), (10, 150), (191, 5)]:
        i, j = lay.size_px - 1 - r, c
        assert np.array_equal(cells[i, j], masks[:, r, c])
        x, y = ego_xy(i, j)
        assert math.isclose(x, (lay.size_px - lay.ego_from_bottom_px - r - 0.5) / lay.px_per_m, abs_tol=1e-9)
        assert math.isclose(y, (lay.size_px / 2 - c - 0.5) / lay.px_per_m, abs_tol=1e-9)


def test_tensor_proto_file_matches_the_runtime_message():
    text = (ROOT / "schemas" / "proto" / "tensor.proto").read_text()
    declared = re.findall(r"^\s*(repeated\s+)?(\w+)\s+(\w+)\s*=\s*(\d+);", text, re.M)
    types = {9: "string", 13: "uint32", 12: "bytes"}
    assert [(bool(rep), typ, name, int(num)) for rep, typ, name, num in declared] == \
        [(label == 3, types[t], name, num) for name, num, t, label in TENSOR_FIELDS]


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_input_gives_clear_errors_and_leaves_no_half_frame(tmp_path, small_schema):
    with pytest.raises(SchemaError):
        McapShardWriter(tmp_path, "shard.zarr", small_schema)
    with pytest.raises(SchemaError, match="chunk_bytes"):
        McapShardWriter(tmp_path, "shard.mcap", small_schema, chunk_bytes=10)
    assert os.listdir(tmp_path) == []
    ep = make_episodes(small_schema, n_episodes=1, n_frames=3)[0]
    w = McapShardWriter(tmp_path, "x.mcap", small_schema)
    with pytest.raises(ShardStateError):
        w.write_frame(ep[0])
    w.begin_episode(EpisodeMeta("ep0", "synthetic", 0))
    w.write_frame(ep[0])
    bad = dict(ep[1], speed=np.float32("nan"))
    with pytest.raises(FrameValueError, match="speed"):
        w.write_frame(bad)
    with pytest.raises(FrameValueError, match="bev.masks"):
        w.write_frame(dict(ep[1], **{"bev.masks": np.zeros((3, 4), np.uint8)}))
    with pytest.raises(FrameValueError, match="float16"):
        w.write_frame(dict(ep[1], **{"teacher.latent": np.full(256, 1e6, np.float32)}))
    with pytest.raises(FrameValueError, match="not jpeg"):
        w.write_frame(dict(ep[1], **{"camera.back.image": EncodedImage(b"\x89PNG....", "jpeg")}))
    with pytest.raises(ShardStateError):
        w.commit()  # mid-episode
    w.write_frame(ep[1])
    w.write_frame(ep[2])
    w.end_episode(EpisodeOutcome("success", 1.0, 3))
    with pytest.raises(ShardStateError, match="already"):
        w.begin_episode(EpisodeMeta("ep0", "synthetic", 0))
    info = w.commit()
    assert info.num_frames == 3
    with open_mcap_shard(tmp_path / "x.mcap") as r:
        assert r.verify() == []
        assert_frames_match(small_schema, r, ep)
        with pytest.raises(SchemaError):
            r.read_field("no.such.field")
        with pytest.raises(RowIndexError):
            r.read_field("speed", [3])
    with pytest.raises(SchemaError, match="different frame schema"):
        open_mcap_shard(tmp_path / "x.mcap", FrameSchema())
