"""Viewers and exports on a real drive: what Foxglove sees in an MCAP shard (colour BEV, route line strip,
full poses, wall-clock time in file order, episode-scoped frames), the Rerun export and the MCAP shard as
Rerun reads them (checked by `rerun rrd verify`), and the LeRobot export as LeRobot's own LeRobotDataset
loads it."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from datatools.export.to_lerobot import feature_map
from datatools.inspect.render import bev_colour
from datatools.store import open_dataset, validate_dataset
from datatools.store.mcap.scan import chunk_bytes, iter_chunk_messages
from typer.testing import CliRunner

from cli.main import app
from helpers import ROOT, SCRIPTS
from helpers.view import collect_drive


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("view") / "ds"
    t0, t1 = collect_drive(root)
    shards = sorted((root / "shards").glob("*.mcap"))
    assert shards
    return root, shards, t0, t1


def decoded(shards: list[Path], topics=None):
    out = []
    protobuf = DecoderFactory()
    for shard in shards:
        with open(shard, "rb") as f:
            for schema, ch, msg in make_reader(f).iter_messages(topics=topics, log_time_order=True):
                if ch.message_encoding == "json":
                    out.append((ch.topic, msg, json.loads(msg.data)))
                else:
                    out.append((ch.topic, msg, protobuf.decoder_for(ch.message_encoding, schema)(msg.data)))
    return out


def stream_times(shard: Path) -> list[int]:
    """Log times of every message in file order, streamed as written (no index)."""
    times = []
    with open(shard, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                times += [t for _, _, t, _ in iter_chunk_messages(chunk_bytes(rec))]
            assert not isinstance(rec, Message)  # every message sits in a chunk
    return times


def test_messages_are_in_time_order_in_the_file_and_start_at_the_collection_clock(drive):
    root, shards, t0, t1 = drive
    for shard in shards:
        times = stream_times(shard)
        assert len(times) > 50 and all(b >= a for a, b in zip(times, times[1:]))
    ds = open_dataset(root)
    ep = ds.episodes.to_pylist()
    assert [e["start_unix_ns"] for e in ep] == sorted(e["start_unix_ns"] for e in ep)
    assert all(t0 <= e["start_unix_ns"] <= t1 for e in ep)
    frames = [(json.loads(msg.data), msg.log_time) for _, msg, _ in decoded(shards, ["/frame"])]
    for e in ep:  # each episode's first frame (t_ns 0) is logged at its wall-clock start
        first = [t for doc, t in frames if doc["episode_id"] == e["episode_id"]][0]
        assert first == e["start_unix_ns"]
    assert validate_dataset(root).ok


def test_frames_are_scoped_by_episode(drive):
    root, shards, _, _ = drive
    ids = set()
    for topic, _, m in decoded(shards):
        if topic == "/frame" or m.DESCRIPTOR.full_name == "drivekit.Tensor":  # no frame of reference
            continue
        if topic.startswith("/tf/"):
            assert m.parent_frame_id.split("/")[0] == m.child_frame_id.split("/")[0]
            ids.add((m.child_frame_id.split("/")[0], m.timestamp.ToNanoseconds()))
        elif m.DESCRIPTOR.full_name == "foxglove.SceneUpdate":
            ids.update((e.frame_id.split("/")[0], e.timestamp.ToNanoseconds()) for e in m.entities)
        else:
            ids.add((m.frame_id.split("/")[0], m.timestamp.ToNanoseconds()))
    ds = open_dataset(root)
    eps = ds.episodes.to_pylist()
    for e in eps:
        rows = ds.episode_rows(e["episode_id"])
        t = [s for ep_id, s in ids if ep_id == e["episode_id"]]
        assert t and min(t) == e["start_unix_ns"] and len(set(t)) == len(rows)
    assert {ep_id for ep_id, _ in ids} == {e["episode_id"] for e in eps}


def test_colour_bev_route_and_point_cloud_pose(drive):
    root, shards, _, _ = drive
    ds = open_dataset(root)
    masks = ds.read_field("bev.masks", np.arange(len(ds)))
    waypoints = ds.read_field("route.waypoints", np.arange(len(ds)))
    msgs = decoded(shards, ["/bev/colour", "/route", "/lidar/points"])
    colour = [m for t, _, m in msgs if t == "/bev/colour"]
    route = [m for t, _, m in msgs if t == "/route"]
    clouds = [m for t, _, m in msgs if t == "/lidar/points"]
    assert len(colour) == len(route) == len(clouds) == len(ds)
    for row in (0, len(ds) - 1):
        img = cv2.imdecode(np.frombuffer(colour[row].data, np.uint8), cv2.IMREAD_COLOR)  # BGR, as show draws it
        assert colour[row].format == "png" and np.array_equal(img, bev_colour(masks[row], ds.schema))
        assert img.any()
        (entity,) = route[row].entities
        (line,) = entity.lines
        assert entity.id == "route" and entity.frame_id.endswith("/ego") and line.type == line.LINE_STRIP
        assert np.array_equal([[p.x, p.y] for p in line.points], waypoints[row].astype(np.float64))
    for c in clouds:  # a full pose: Rerun refuses a PointCloud whose pose has no position
        assert c.HasField("pose") and c.pose.HasField("position") and c.pose.HasField("orientation")
        assert c.pose.orientation.w == 1.0


def test_episodes_of_one_shard_follow_each_other_in_time_with_or_without_a_clock(tmp_path):
    from datatools.store.base import EpisodeMeta, EpisodeOutcome
    from datatools.store.mcap import McapShardWriter, open_mcap_shard
    from helpers.store import assert_field_equal, episodes, small_schema

    schema = small_schema()
    eps = episodes(schema, 4, 3)
    starts = [5_000_000_000_000, 0, 5_000_000_000_100, 0]  # the third starts "before" the second ended
    w = McapShardWriter(tmp_path, "s.mcap", schema, chunk_size=16 << 10)
    for ep, start in zip(eps, starts):
        w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "synthetic", 0, start_unix_ns=start))
        for fr in ep:
            w.write_frame(fr)
        w.end_episode(EpisodeOutcome("success", 1.0, len(ep)))
    w.commit()
    times = stream_times(tmp_path / "s.mcap")
    assert all(b >= a for a, b in zip(times, times[1:]))
    with open(tmp_path / "s.mcap", "rb") as f:
        t = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/frame"])]
    assert t[0] == starts[0] and all(b > a for a, b in zip(t, t[1:]))
    with open_mcap_shard(tmp_path / "s.mcap") as r:
        assert r.verify() == [] and [e.meta.start_unix_ns for e in r.episodes] == starts
        frames = [f for ep in eps for f in ep]
        for name in ("speed", "action.final", "episode_id", "bev.masks"):
            for got, want in zip(r.read_field(name), frames):
                assert_field_equal(schema[name], got, want[name])


# ---------------------------------------------------------------------------------------------- Rerun
def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or pytest.skip("no rerun CLI"))


def rrd_verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300)


def test_rerun_export_verifies_and_holds_the_drive(drive, tmp_path):
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    root, _, _, _ = drive
    out = tmp_path / "drive.rrd"
    r = CliRunner().invoke(app, ["export", str(root), "--to", "rerun", "-o", str(out)])
    assert r.exit_code == 0, r.output
    v = rrd_verify(out)
    assert v.returncode == 0, v.stdout + v.stderr
    ds = open_dataset(root)
    speeds: dict[str, list[float]] = {}
    entities = set()
    lidar_rows = 0
    for chunk in RrdReader(out).stream().to_chunks():
        entities.add(chunk.entity_path)
        batch = chunk.to_record_batch()
        cols = {f.name: batch.column(i) for i, f in enumerate(batch.schema)}
        if chunk.entity_path.endswith("/plots/speed"):
            col = next(c for n, c in cols.items() if n.endswith("scalars"))
            speeds.setdefault(chunk.entity_path.split("/")[1], []).extend(
                x[0] for x in col.to_pylist() if x is not None)
        if chunk.entity_path.endswith("/world/ego/lidar"):
            col = next(c for n, c in cols.items() if n.endswith("positions"))
            lidar_rows += sum(len(x) for x in col.to_pylist() if x is not None)
    for e in ds.episodes["episode_id"].to_pylist():
        rows = ds.episode_rows(e)
        for sub in ("world/ego", "world/ego/lidar", "world/ego/route", "world/ego/camera/front/image",
                    "world/ego/camera/back", "bev", "plots/speed", "plots/action/final/steer", "plots/rule_override"):
            assert f"/{e}/{sub}" in entities, (e, sub)
        assert np.allclose(speeds[e], ds.read_field("speed", rows), atol=1e-6)
    assert lidar_rows == int(ds.read_field("lidar.num_points", np.arange(len(ds))).sum()) > 0
    again = CliRunner().invoke(app, ["export", str(root), "--to", "rerun", "-o", str(out)])
    assert again.exit_code != 0 and "already exists" in again.output and "Traceback" not in again.output


def test_mcap_shard_converted_by_rerun_verifies(drive, tmp_path):
    pytest.importorskip("rerun")
    _, shards, _, _ = drive
    for shard in shards:
        rrd = tmp_path / (shard.stem + ".rrd")
        c = subprocess.run([rerun_cli(), "mcap", "convert", str(shard), "-o", str(rrd)], capture_output=True,
                           text=True, timeout=300)
        assert c.returncode == 0, c.stderr
        v = rrd_verify(rrd)
        assert v.returncode == 0, v.stdout + v.stderr


def test_export_refuses_bad_targets_with_one_line(drive, tmp_path):
    root, _, _, _ = drive
    for args in (["--to", "tensorflow", "-o", str(tmp_path / "x")], ["--to", "rerun"],
                 ["--to", "lerobot", "-o", str(tmp_path / "y")]):
        r = CliRunner().invoke(app, ["export", str(root), *args])
        assert r.exit_code == 2 and "Traceback" not in r.output, args
    r = CliRunner().invoke(app, ["export", str(tmp_path / "missing"), "--to", "lerobot", str(tmp_path / "z")])
    assert r.exit_code != 0 and "Traceback" not in r.output


# ---------------------------------------------------------------------------------------------- objects
def test_objects_field_matches_the_bev_and_shows_as_cubes(drive):
    from datatools.bev.rasterize import ego_to_pixel
    from schemas import OBJECT_COLUMNS

    root, shards, _, _ = drive
    ds = open_dataset(root)
    lay = ds.schema.layout
    assert ds.schema["objects"].privileged and ds.schema["objects"].frame == "ego"
    rows = np.arange(len(ds))
    objs = ds.read_field("objects", rows)
    masks = ds.read_field("bev.masks", rows)
    c = {n: i for i, n in enumerate(OBJECT_COLUMNS)}
    ch = lay.channel_index("vehicle.t-1")  # the current frame's vehicle boxes
    checked = hits = 0
    for row in rows:
        live = objs[row][objs[row][:, c["valid"]] > 0]
        assert np.all(np.diff(np.hypot(live[:, c["x"]], live[:, c["y"]])) >= 0)  # nearest first
        for o in live[live[:, c["kind"]] == 0]:
            u, v = ego_to_pixel(np.array([o[c["x"]], o[c["y"]]]), lay)
            if 2 <= u < lay.size_px - 2 and 2 <= v < lay.size_px - 2:
                checked += 1
                hits += masks[row, ch, int(v), int(u)] > 0
    assert checked > 0 and hits == checked  # every box centre lies on a vehicle of the BEV raster
    ids = [set(objs[r][objs[r][:, c["valid"]] > 0, c["id"]].astype(int)) for r in rows]
    assert any(a & b for a, b in zip(ids, ids[1:]))  # ids are stable from frame to frame
    got = sorted((round(cube.pose.position.x, 3), round(cube.pose.position.y, 3), round(cube.size.x, 3))
                 for _, _, m in decoded(shards, ["/objects/boxes"]) for e in m.entities for cube in e.cubes)
    want = sorted((round(float(o[c["x"]]), 3), round(float(o[c["y"]]), 3), round(float(o[c["length"]]), 3))
                  for r in rows for o in objs[r][objs[r][:, c["valid"]] > 0])
    assert got == want and len(got) > 0


# ---------------------------------------------------------------------------------------------- LeRobot
def lerobot_python() -> str | None:
    """LeRobot lives in its own environment (its own torch, torchvision, torchcodec):
    DRIVEKIT_LEROBOT_PYTHON, or the .venv-lerobot that scripts/setup_lerobot.sh makes."""
    py = os.environ.get("DRIVEKIT_LEROBOT_PYTHON") or str(ROOT / ".venv-lerobot/bin/python")
    return py if Path(py).exists() else None


def test_lerobot_export_loads_with_lerobots_own_dataset_class(drive, tmp_path):
    from schemas import OBJECT_COLUMNS  # noqa: F401  (the objects field travels too)

    py = lerobot_python()
    if py is None:
        if os.environ.get("DRIVEKIT_REQUIRE_LEROBOT"):  # CI builds it: missing there is a failure, not a skip
            pytest.fail("no LeRobot environment, though DRIVEKIT_REQUIRE_LEROBOT is set")
        pytest.skip("no LeRobot environment (scripts/setup_lerobot.sh)")
    root, _, _, _ = drive
    dst = tmp_path / "lerobot"
    r = CliRunner().invoke(app, ["export", str(root), "--to", "lerobot", str(dst), "--repo-id", "drivekit/test"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "items.npz"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "PYTHONPATH": ""}
    p = subprocess.run([py, str(SCRIPTS / "lerobot_load.py"), str(dst), "drivekit/test", str(out)],
                       capture_output=True, text=True, timeout=900, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    got = np.load(out)
    meta = json.loads(str(got["__meta__"]))
    ds = open_dataset(root)
    ep_ids = ds.episodes["episode_id"].to_pylist()
    rows = np.concatenate([ds.episode_rows(e) for e in ep_ids])
    want = ds.read_fields(ds.schema.names, rows)
    assert meta["video_backend"] == "torchcodec"
    assert meta["num_frames"] == len(ds) and meta["num_episodes"] == len(ep_ids) and meta["fps"] == 2
    assert meta["episode_lengths"] == [len(ds.episode_rows(e)) for e in ep_ids]
    assert sorted(meta["video_keys"]) == ["observation.images.back", "observation.images.front"]
    assert np.array_equal(got["index"], np.arange(len(ds))) and got["index"].dtype == np.int64
    starts = np.cumsum([0] + meta["episode_lengths"][:-1])
    assert np.array_equal(got["frame_index"], np.arange(len(ds)) - np.repeat(starts, meta["episode_lengths"]))
    assert np.allclose(got["timestamp"], want["t_ns"] / 1e9, atol=1e-6)
    assert np.array_equal(got["action"], want["action.final"])
    assert np.array_equal(got["observation.state"], want["measurements"])
    keys = feature_map(ds.schema)  # drivekit field -> LeRobot key (action, observation.state, images renamed)
    exact = [n for n in ds.schema.names if not n.startswith("camera.") or not n.endswith(".image")]
    for name in exact:  # every other field, bit-exact (float16 widened to float32), strings as strings
        g, w = got[keys[name]], want[name]
        if ds.schema[name].dtype == "str":
            assert list(g) == list(w), name
        else:
            assert np.array_equal(g.reshape(np.shape(w)), np.asarray(w, g.dtype)), name
    for cam in ("front", "back"):  # H.264 video: close, not exact
        g, w = got[f"observation.images.{cam}"].astype(int), want[f"camera.{cam}.image"].astype(int)
        assert g.shape == w.shape and np.abs(g - w).mean() < 4.0, np.abs(g - w).mean()
    assert {"action", "observation.state", "observation.images.front", "speed", "objects"} <= set(meta["stats_keys"])
