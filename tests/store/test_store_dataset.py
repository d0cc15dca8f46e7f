"""DatasetWriter + open_dataset: rolling, validation at write time, remote roots, threads, disk full, versions."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from datatools.store import DatasetWriter, EpisodeMeta, EpisodeOutcome, finalize_dataset, open_dataset
from schemas import (DatasetNotFoundError, FrameValueError, SchemaError, TeacherMismatchError, UnknownVersionError)
from helpers import ROOT
from helpers.store import FORMATS, MCAP_AVAILABLE, assert_field_equal, episodes, small_schema, write



@pytest.mark.parametrize("fmt", FORMATS)
def test_shards_roll_at_episode_ends_only(tmp_path, fmt):
    schema = small_schema()
    eps = episodes(schema, 5, 7)
    write(tmp_path / "ds", schema, eps, fmt, max_shard_frames=10)
    ds = open_dataset(tmp_path / "ds")
    assert ds.manifest.format == fmt and ds.manifest.counts == {"episodes": 5, "frames": len(ds), "shards": 3}
    assert len(ds) == sum(map(len, eps))
    # every episode lives in exactly one shard, in order
    by_ep = {}
    for ep_id, shard in zip(ds.index["episode_id"].to_pylist(), ds.index["shard"].to_pylist()):
        by_ep.setdefault(ep_id, set()).add(shard)
    assert all(len(s) == 1 for s in by_ep.values()) and len(by_ep) == 5
    rows = ds.episode_rows(eps[3][0]["episode_id"])
    got = ds.read_fields(["step", "bev.masks"], rows)
    assert got["step"].tolist() == list(range(len(eps[3])))
    assert np.array_equal(got["bev.masks"], np.stack([f["bev.masks"] for f in eps[3]]))
    frames = list(ds.episode_frames(eps[1][0]["episode_id"], fields=["episode_id", "t_ns"]))
    assert [f["t_ns"] for f in frames] == [f["t_ns"] for f in eps[1]]


def test_random_rows_across_shards_come_back_in_order(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 4, 6)
    write(tmp_path, schema, eps, max_shard_frames=8)
    ds = open_dataset(tmp_path)
    flat = [f for ep in eps for f in ep]
    order = {(f["episode_id"], int(f["step"])): f for f in flat}
    rows = np.random.default_rng(1).permutation(len(ds))[:15]
    got = ds.read_fields(schema.names, rows)
    for k, r in enumerate(rows):
        want = order[(got["episode_id"][k], int(got["step"][k]))]
        for spec in schema:
            assert_field_equal(spec, got[spec.name][k], want[spec.name])
    assert ds.read_frame(-1)["episode_id"] == ds.index["episode_id"][-1].as_py()


def test_nan_is_refused_with_the_field_named_and_not_written(tmp_path):
    schema = small_schema()
    ep = episodes(schema, 1, 4)[0]
    bad = dict(ep[2], **{"teacher.latent": ep[2]["teacher.latent"].copy()})
    bad["teacher.latent"][7] = np.nan
    with DatasetWriter(tmp_path, schema) as w:
        w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "s", 0))
        w.write_frame(ep[0])
        w.write_frame(ep[1])
        with pytest.raises(FrameValueError, match=r"teacher\.latent.*NaN"):
            w.write_frame(bad)
        with pytest.raises(FrameValueError, match="episode_id"):
            w.write_frame(dict(ep[3], episode_id="someone-else"))
        w.write_frame(ep[3])  # the episode stays open after a refused frame
        w.end_episode(EpisodeOutcome("success", 1.0, 4))
    ds = open_dataset(tmp_path)
    assert ds.read_field("step", np.arange(len(ds))).tolist() == [0, 1, 3]
    assert np.isfinite(ds.read_field("teacher.latent", np.arange(len(ds)))).all()


def test_abort_and_unfinished_episodes_are_not_stored(tmp_path):
    schema = small_schema()
    eps = episodes(schema, 3, 4)
    with pytest.warns(UserWarning, match="not ended"):
        with DatasetWriter(tmp_path, schema) as w:
            for i, ep in enumerate(eps):
                w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "s", i))
                for f in ep:
                    w.write_frame(f)
                if i == 0:
                    w.abort_episode()
                elif i == 1:
                    w.end_episode(EpisodeOutcome("collision", 0.4, 4, collision_step=3))
    ds = open_dataset(tmp_path)
    assert ds.episodes["episode_id"].to_pylist() == [eps[1][0]["episode_id"]]
    assert ds.episodes["outcome"].to_pylist() == ["collision"] and ds.episodes["collision_step"][0].as_py() == 3


def test_existing_dataset_must_match(tmp_path):
    schema = small_schema()
    write(tmp_path, schema, episodes(schema, 1, 2), teacher_sha256="a" * 64)
    with pytest.raises(SchemaError, match="different frame schema.*lidar"):
        DatasetWriter(tmp_path, small_schema(lidar_max_points=32))
    if MCAP_AVAILABLE:
        with pytest.raises(SchemaError, match="holds zarr shards"):
            DatasetWriter(tmp_path, schema, format="mcap")
    with pytest.raises(TeacherMismatchError, match="aaaaaaaaaaaa"):
        DatasetWriter(tmp_path, schema, teacher_sha256="b" * 64)
    with pytest.raises(SchemaError, match="unknown shard format"):
        DatasetWriter(tmp_path, schema, format="hdf5")
    # a second worker appends its own shards to the same root
    write(tmp_path, schema, episodes(schema, 2, 2, seed=5), worker=1, teacher_sha256="a" * 64)
    ds = open_dataset(tmp_path)
    assert sorted(set(ds.episodes["worker"].to_pylist())) == [0, 1] and ds.episodes.num_rows == 3
    assert [s.split("-")[0] for s in ds.shard_names] == ["w00", "w01"]


def test_the_encoder_process_writes_nothing_to_stderr(tmp_path, capfd):
    """The child inherits the collector's stderr: a clean shard leaves no line there (it once printed runpy's
    RuntimeWarning, started as `python -m` of a module its package had already imported)."""
    schema = small_schema()
    with DatasetWriter(tmp_path / "t", schema, encoder="process") as w:
        ep = episodes(schema, 1, 3)[0]
        w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "s", 0))
        for f in ep:
            w.write_frame(f)
        w.end_episode(EpisodeOutcome("success", 1.0, len(ep)))
    assert len(open_dataset(tmp_path / "t")) == 3
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_background_encoder_matches_and_reports_errors(tmp_path, mode):
    schema = small_schema()
    eps = episodes(schema, 3, 5)
    buf = {k: np.array(v, copy=True) if isinstance(v, np.ndarray) else v for k, v in eps[0][0].items()}
    with DatasetWriter(tmp_path / "t", schema, encoder=mode, max_shard_frames=6) as w:
        for i, ep in enumerate(eps):
            w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "s", i))
            for f in ep:
                for k, v in f.items():  # the caller reuses one buffer, as a collector does
                    if isinstance(v, np.ndarray):
                        buf[k][...] = v
                    else:
                        buf[k] = v
                w.write_frame(buf)
            w.end_episode(EpisodeOutcome("success", 1.0, len(ep)))
    write(tmp_path / "s", schema, eps, max_shard_frames=6)
    a, b = open_dataset(tmp_path / "t"), open_dataset(tmp_path / "s")
    assert len(a) == len(b) and len(a.shard_names) == len(b.shard_names) == 2
    rows = np.arange(len(a))
    for name in ("bev.masks", "teacher.cnn2", "lidar.points", "episode_id", "step"):
        va, vb = a.read_field(name, rows), b.read_field(name, rows)
        assert (va == vb) if isinstance(va, list) else np.array_equal(va, vb), name
    # an error raised on the writer thread reaches the caller at its next call
    w = DatasetWriter(tmp_path / "t2", schema, encoder=mode)
    for _ in range(2):  # the same episode id twice in one shard: the shard writer refuses the second
        w.begin_episode(EpisodeMeta("twice", "s", 0))
        w.write_frame(dict(eps[0][0], episode_id="twice"))
        w.end_episode(EpisodeOutcome("success", 1.0, 1))
    with pytest.raises(SchemaError, match="already in shard"):
        w.flush()
    # after the error the writer goes on: a later episode is stored, the first one too
    w.begin_episode(EpisodeMeta("later", "s", 1))
    w.write_frame(dict(eps[1][0], episode_id="later"))
    w.end_episode(EpisodeOutcome("success", 1.0, 1))
    w.close()
    assert sorted(open_dataset(tmp_path / "t2").episodes["episode_id"].to_pylist()) == ["later", "twice"]
    with pytest.raises(SchemaError, match="encoder must be"):
        DatasetWriter(tmp_path / "t3", schema, encoder="fork")


def test_memory_url_round_trip(tmp_path, monkeypatch):
    monkeypatch.setenv("DRIVEKIT_CACHE", str(tmp_path / "cache"))
    schema = small_schema()
    eps = episodes(schema, 3, 4)
    url = f"memory://drivekit-test-{tmp_path.name}"
    write(url, schema, eps, max_shard_frames=5)
    import fsspec
    fs = fsspec.filesystem("memory")
    names = [p.rsplit("/", 1)[1] for p in fs.ls(url.split("://")[1] + "/shards", detail=False)]
    assert len(names) == 2 and not [n for n in names if n.startswith(".tmp-")]
    ds = open_dataset(url)
    assert len(ds) == sum(map(len, eps)) and ds.manifest.counts["episodes"] == 3
    got = ds.read_frame(len(eps[0]))
    for spec in schema:
        assert_field_equal(spec, got[spec.name], eps[1][0][spec.name])
    assert list((tmp_path / "cache").rglob("*.zarr")), "remote shards are read from a local cache"
    fs.rm(url.split("://")[1], recursive=True)


def test_missing_and_unknown_versions_are_refused(tmp_path):
    with pytest.raises(DatasetNotFoundError, match="does not exist"):
        open_dataset(tmp_path / "nope")
    tmp_path.joinpath("empty").mkdir()
    with pytest.raises(DatasetNotFoundError, match="dataset.json not found"):
        open_dataset(tmp_path / "empty")
    schema = small_schema()
    write(tmp_path / "ds", schema, episodes(schema, 1, 2))
    idx = pq.read_table(tmp_path / "ds" / "index.parquet")
    pq.write_table(idx.replace_schema_metadata({b"drivekit.table": b"index", b"drivekit.version": b"9"}),
                   tmp_path / "ds" / "index.parquet")
    with pytest.raises(UnknownVersionError, match="index table version '9'.*--rebuild"):
        open_dataset(tmp_path / "ds")
    finalize_dataset(tmp_path / "ds")
    assert len(open_dataset(tmp_path / "ds")) == 2
    m = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    m["schema"]["version"] = 7
    (tmp_path / "ds" / "dataset.json").write_text(json.dumps(m))
    with pytest.raises(UnknownVersionError, match="frame schema version 7"):
        open_dataset(tmp_path / "ds")


def test_stale_index_is_rebuilt_in_memory(tmp_path):
    schema = small_schema()
    write(tmp_path, schema, episodes(schema, 2, 3), max_shard_frames=3)
    shard = sorted((tmp_path / "shards").iterdir())[0]
    shutil.move(str(shard), str(tmp_path / shard.name))  # a shard disappears behind the index's back
    with pytest.warns(UserWarning, match="out of date"):
        ds = open_dataset(tmp_path)
    assert ds.episodes.num_rows == 1 and len(ds) == ds.episodes["num_frames"][0].as_py()


KILLED_WRITER = textwrap.dedent("""
    import sys, time
    sys.path[:0] = [{root!r}, {tests!r}]
    from helpers.store import episodes, small_schema
    from datatools.store import DatasetWriter, EpisodeMeta, EpisodeOutcome
    schema = small_schema()
    eps = episodes(schema, 4, 6)
    mode = sys.argv[2]
    w = DatasetWriter(sys.argv[1], schema, max_shard_frames=10_000, encoder=mode)
    for i, ep in enumerate(eps):
        w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "synthetic", i))
        for f in ep[: (len(ep) if i < 3 else 4)]:
            w.write_frame(f)
        if i < 3:
            w.end_episode(EpisodeOutcome("success", 1.0, len(ep)))
    w.flush()
    print("READY", w._encoder.proc.pid if mode == "process" else 0, flush=True)
    time.sleep(60)
""")


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("mode", ["inline", "process"])
def test_killed_writer_leaves_only_a_temp_shard_that_repair_salvages(tmp_path, mode):
    from datatools.store import repair_dataset, validate_dataset
    root = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER.format(root=str(ROOT), tests=str(ROOT / "tests")),
                             str(root), mode], stdout=subprocess.PIPE, text=True)
    try:
        ready, child = proc.stdout.readline().split()
        assert ready == "READY"
    finally:
        proc.kill()  # SIGKILL of the collector's process only: no cleanup runs
        proc.wait(timeout=30)
    if mode == "process":  # its encoder process sees the closed pipe and leaves without committing
        deadline = time.time() + 20
        while _running(int(child)) and time.time() < deadline:
            time.sleep(0.1)
        assert not _running(int(child)), "the writer process outlived its collector"
    entries = [p.name for p in (root / "shards").iterdir()]
    assert len(entries) == 1 and entries[0].startswith(".tmp-"), entries
    assert not (root / "index.parquet").exists()
    rep = validate_dataset(root)
    assert not rep.ok and any("interrupted write" in p for p in rep.problems)
    fixed = repair_dataset(root)
    assert fixed.salvaged_episodes == 3
    after = validate_dataset(root)
    assert after.ok, after.problems
    ds = open_dataset(root)
    schema = small_schema()
    eps = episodes(schema, 4, 6)
    assert ds.episodes["episode_id"].to_pylist() == [ep[0]["episode_id"] for ep in eps[:3]]
    flat = [f for ep in eps[:3] for f in ep]
    got = ds.read_fields(schema.names, np.arange(len(ds)))
    assert len(ds) == len(flat)
    for k in (0, len(eps[0]), len(flat) - 1):
        for spec in schema:
            assert_field_equal(spec, got[spec.name][k], flat[k][spec.name])
    # format v2 holds an unfinished episode's frames in the writer until the episode ends or an outer chunk
    # (64 frames) fills, so none of its 4 frames reached the disk: the temp shard goes once its complete
    # episodes are safe (frames of an unfinished episode that did reach the disk would be quarantined)
    assert fixed.removed == entries and not (root / "shards" / ".quarantine").exists()


DISK_FULL = textwrap.dedent("""
    import json, sys
    sys.path[:0] = [{root!r}, {tests!r}]
    from helpers.store import episodes, small_schema
    from datatools.store import DatasetWriter, EpisodeMeta, EpisodeOutcome, open_dataset, validate_dataset
    from schemas import StorageFullError
    schema = small_schema()
    root = sys.argv[1] + "/ds"
    ballast = sys.argv[1] + "/ballast"  # freed after the error, so the index can be written
    with open(ballast, "wb") as f:
        f.write(b"x" * (1 << 18))
    committed, error = 0, None
    mode = sys.argv[2]
    w = DatasetWriter(root, schema, max_shard_frames=4, finalize_on_close=False, encoder=mode)
    try:
        for i, ep in enumerate(episodes(schema, 400, 4)):
            w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "synthetic", i))
            for f in ep:
                w.write_frame(f)
            w.end_episode(EpisodeOutcome("success", 1.0, len(ep)))
        w.flush()
    except StorageFullError as e:
        error = str(e)
    import os
    left = sorted(os.listdir(root + "/shards"))
    os.remove(ballast)
    from datatools.store import finalize_dataset
    finalize_dataset(root)
    rep = validate_dataset(root)
    ds = open_dataset(root)
    print(json.dumps({{"error": error, "left": left, "ok": rep.ok, "problems": rep.problems,
                      "frames": len(ds), "committed": len(w.committed),
                      "committed_frames": sum(i.num_frames for i in w.committed)}}))
""")


@pytest.mark.parametrize("mode", ["inline", "process"])
def test_disk_full_discards_the_partial_shard_and_keeps_committed_ones(tmp_path, mode):
    """A real ENOSPC: the writer runs in a private mount namespace on a 3 MiB tmpfs (in "process" mode the
    error is raised in the encoder process and reaches the caller at its next call)."""
    script = DISK_FULL.format(root=str(ROOT), tests=str(ROOT / "tests"))
    cmd = ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
           f'mount -t tmpfs -o size=3m tmpfs "$0" && exec "{sys.executable}" -c "$1" "$0" "$2"', str(tmp_path),
           script, mode]
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare to mount a small tmpfs")
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if res.returncode != 0 and "mount" in res.stderr.lower() and "{" not in res.stdout:
        pytest.skip(f"cannot mount a private tmpfs here: {res.stderr.strip()[:200]}")
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["error"] and "disk full" in out["error"] and "discarded" in out["error"]
    assert out["committed"] >= 1 and out["frames"] == out["committed_frames"]
    assert not [n for n in out["left"] if n.startswith(".tmp-")], "the partial shard is removed"
    assert out["ok"], out["problems"]
