"""An `s3://` root for real: collect -> validate -> train through s3fs against a local S3 server (moto's
server mode, started here), with the collector SIGKILLed while it writes and uploads its shards.

While the collector runs, the test lists the bucket as fast as it can: every shard drivekit counts as
committed must already hold every object it ends with (nothing half-uploaded is visible under its final
name), and the kill lands while a shard is being uploaded when the poll sees one. `--resume` then removes
what the kill left and `validate` is clean.
"""
from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from helpers import ROOT

pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")

BUCKET = "drivekit-test"
EPISODES = 2


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A moto S3 server on a free local port, the environment s3fs reads its endpoint and keys from, a bucket."""
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = {"AWS_ENDPOINT_URL": f"http://{host}:{port}", "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "DRIVEKIT_CACHE": str(tmp_path_factory.mktemp("s3-cache"))}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import s3fs
    fs = s3fs.S3FileSystem(use_listings_cache=False)  # the test's own view of the bucket, never cached
    fs.mkdir(BUCKET)
    try:
        yield fs, env
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


def _env(env: dict) -> dict:
    """This process's environment less any root-lock token (a child holding one would count as our worker)."""
    return {**{k: v for k, v in os.environ.items() if not k.startswith("DRIVEKIT_ROOT_LOCK_")}, **env,
            "PYTHONPATH": str(ROOT)}


def _drivekit(args, env, **kw):
    return subprocess.run([sys.executable, "-m", "cli.main", *map(str, args)], capture_output=True, text=True,
                          env=_env(env), timeout=kw.pop("timeout", 480), **kw)


def _objects(fs, prefix: str) -> dict[str, set[str]]:
    """Every object under shards/, grouped by the entry (shard) it belongs to."""
    out: dict[str, set[str]] = {}
    for p in fs.find(f"{prefix}/shards"):
        top, _, rest = p[len(prefix) + len("/shards/"):].partition("/")
        out.setdefault(top, set()).add(rest)
    return out


def _half_uploaded(objects: dict[str, set[str]]) -> list[str]:
    """Shard folders whose group zarr.json (uploaded last) is not there yet."""
    return [n for n, objs in objects.items() if n.endswith(".zarr") and "zarr.json" not in objs]


def test_collect_kill_resume_validate_train_on_s3(s3, tmp_path):
    from datatools.store.location import DatasetLocation
    from datatools.sim.benchmarks import load_benchmark
    from datatools.collect import plan_episodes

    fs, env = s3
    url = f"s3://{BUCKET}/ds"
    prefix = f"{BUCKET}/ds"
    cmd = ["collect", "--out", url, "--benchmark", "smoke", "--split", "train", "--episodes", EPISODES,
           "--max-steps", 8, "--store-every", 2, "--shard-frames", 1, "--no-sensors", "--quiet",
           "--workers", 1]
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", *map(str, cmd)], start_new_session=True,
                            env=_env(env), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    loc = DatasetLocation(url)
    seen: dict[str, set[str]] = {}  # committed shard -> the objects it held when drivekit first listed it
    mid_upload = False
    deadline = time.time() + 400  # (a loaded machine runs the collector slowly)
    while time.time() < deadline and proc.poll() is None:
        committed = set(loc.committed_shards())
        objects = _objects(fs, prefix)
        for name in committed - set(seen):
            seen[name] = objects.get(name, set())
        if _half_uploaded(objects):
            mid_upload = True  # a shard's objects are arriving: kill the collector now
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the collector ended before it could be killed: " + proc.stderr.read().decode()[-800:]
    os.killpg(proc.pid, signal.SIGKILL)  # the collector and its writer, mid-upload of a shard
    proc.wait()
    assert mid_upload
    left = _objects(fs, prefix)
    interrupted = _half_uploaded(left)
    seen.update({n: objs for n, objs in left.items() if n not in seen and n not in interrupted})
    assert interrupted, "the kill left nothing half-uploaded behind"
    after = DatasetLocation(url)
    assert not set(interrupted) & set(after.committed_shards())  # not visible as a shard
    assert set(interrupted) <= set(after.temp_shards())  # but known as an interrupted write

    # the lock of the killed collector (this host, pid gone) is taken over; the half-upload is removed
    r = _drivekit(cmd + ["--resume"], env)
    assert r.returncode == 0, r.stderr[-2000:]
    final = _objects(fs, prefix)
    for name, objs in seen.items():
        assert final[name] == objs, f"{name} changed after it was listed as committed"
    assert not [n for n in final if n.startswith(".tmp-")] and not set(interrupted) & set(final)
    assert not fs.exists(f"{prefix}/.drivekit.lock")

    r = _drivekit(["validate", url, "--json"], env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rep = json.loads(r.stdout)
    assert rep["ok"] and rep["problems"] == [] and rep["episodes"] == EPISODES, rep
    planned = plan_episodes(load_benchmark("smoke").split("train"), EPISODES, prefix="smoke-train-")
    from datatools.store import open_dataset
    ds = open_dataset(url)
    assert sorted(ds.episodes["episode_id"].to_pylist()) == sorted(p.episode_id for p in planned)

    # train reads the frames straight from the bucket (through the local shard cache)
    out = tmp_path / "teacher.pt"
    r = _drivekit(["teacher", "train", "--data", url, "--out", out, "--epochs", 1, "--max-steps", 2, "--threads", 1,
                   "--quiet"], env)
    assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-1500:]
    steps = re.search(r"(\d+) steps, (\d+) train", r.stdout)
    assert out.stat().st_size > 0 and steps and int(steps[1]) >= 1 and int(steps[2]) > 0, r.stdout


def test_second_writer_on_an_s3_root_is_refused_in_one_line(s3):
    """The remote root lock: a conditional create, so a second writer sees the first one's lock object."""
    from datatools.store.lock import root_lock
    from schemas.errors import RootLockedError

    fs, env = s3
    url = f"s3://{BUCKET}/locked"
    with root_lock(url, "collect"):
        holder = json.loads(fs.cat(f"{BUCKET}/locked/.drivekit.lock"))
        assert holder["pid"] == os.getpid()
        r = _drivekit(["index", url, "--rebuild"], env, timeout=120)
        assert r.returncode == RootLockedError.exit_code, r.stdout + r.stderr
        lines = [x for x in r.stderr.splitlines() if x.strip()]
        assert len(lines) == 1 and f"pid {os.getpid()}" in lines[0] and "collect" in lines[0], r.stderr
    assert not fs.exists(f"{BUCKET}/locked/.drivekit.lock")
