"""Fault injection: each case damages a fresh tiny dataset (or passes a bad argument), runs the real command,
and measures what a user would see: a traceback or not, one error line or not, the exit code, and, where the
command touches data, the frames of whole episodes lost and the values made up.

Every case records its measurements (RESULTS); with DRIVEKIT_FAULTS_REPORT=path set the module writes them
to that JSON file, which scripts/reliability_table.py turns into the README's Reliability table.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from datatools.store import open_dataset
from schemas.errors import RootLockedError
from helpers import ROOT
from helpers.store import episodes, small_schema, write

runner = CliRunner()
RESULTS: list[dict] = []


def _save() -> None:
    """Write the records so far (a run cut short still leaves what it measured)."""
    path = os.environ.get("DRIVEKIT_FAULTS_REPORT")
    if path:
        Path(path).write_text(json.dumps(RESULTS, indent=1))


@pytest.fixture(autouse=True)
def _report():
    yield
    _save()


# ------------------------------------------------------------------------------------------------ helpers
@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """3 episodes (8, 9, 10 frames) in one zarr shard, and the frames as written."""
    schema = small_schema()
    eps = episodes(schema, 3, 8)
    root = tmp_path_factory.mktemp("faults") / "ds"
    write(root, schema, eps)
    return root, schema, eps


@pytest.fixture()
def fresh(pristine, tmp_path):
    """A copy of the pristine dataset for one case to damage."""
    root, schema, eps = pristine
    dst = tmp_path / "ds"
    shutil.copytree(root, dst)
    return dst, schema, eps


def shard_of(root: Path) -> Path:
    return next(p for p in (root / "shards").iterdir() if not p.name.startswith("."))


def invoke(*args) -> dict:
    """Run one command in-process; what a user sees: exit code, error lines, traceback or not."""
    res = runner.invoke(app, [str(a) for a in args])
    out = res.output
    crashed = res.exception is not None and not isinstance(res.exception, SystemExit)
    errors = [ln for ln in out.splitlines() if ln.startswith("error:")]
    return {"rc": res.exit_code, "output": out, "traceback": "Traceback" in out or crashed, "error_lines": errors}


def audit(root: Path, schema, eps, damaged: set[str] = frozenset()) -> tuple[int, int]:
    """(frames of whole episodes no longer readable, frames readable with values that were never written).

    An episode the fault damaged may be gone (it is quarantined, not lost); every other episode must read
    back exactly. A lossy camera is compared within its stated bound."""
    try:
        ds = open_dataset(root)
    except Exception:
        return sum(len(e) for e in eps if e[0]["episode_id"] not in damaged), 0
    lost = made_up = 0
    present = set(ds.episodes["episode_id"].to_pylist())
    for ep in eps:
        eid = ep[0]["episode_id"]
        if eid not in present:
            lost += 0 if eid in damaged else len(ep)
            continue
        try:
            frames = list(ds.episode_frames(eid))
        except Exception:
            lost += 0 if eid in damaged else len(ep)
            continue
        for got, want in zip(frames, ep):
            if not _same_frame(schema, got, want):
                made_up += 1
    return lost, made_up


def _same_frame(schema, got, want) -> bool:
    for spec in schema:
        g, w = got[spec.name], want[spec.name]
        if spec.dtype == "str":
            if g != w:
                return False
            continue
        g, w = np.asarray(g), np.asarray(w)
        if g.shape != w.shape:
            return False
        if spec.codec == "jpeg":
            if np.abs(g.astype(np.float64) - w).mean() > spec.lossy_tol:
                return False
        elif spec.codec == "f16":
            if not np.all(np.abs(g.astype(np.float64) - w) <= np.abs(w) * 2.0 ** -11 + 6e-8):
                return False
        elif not np.array_equal(g, w.astype(g.dtype)):
            return False
    return True


def record(cls: str, case: str, r: dict, lost: int = 0, made_up: int = 0) -> dict:
    RESULTS.append({"class": cls, "case": case, "rc": r["rc"], "traceback": bool(r["traceback"]),
                    "one_line": len(r["error_lines"]) == 1 if r["rc"] not in (0,) else True,
                    "frames_lost": lost, "made_up": made_up})
    return RESULTS[-1]


def refused(rec: dict, r: dict, code: int | None = None) -> None:
    """A refused input: one error line, a non-zero exit, no traceback."""
    assert not rec["traceback"], r["output"]
    assert r["rc"] != 0, r["output"]
    if code is not None:
        assert r["rc"] == code, r["output"]
    assert rec["one_line"], r["output"]


# ------------------------------------------------------------------------------------- exit (defect 1)
def test_error_paths_never_abort_at_exit(pristine):
    """A failing command ends with its own exit code 30 times out of 30 (pyarrow's native pools, started by the
    parquet reads, once made some runs abort with `terminate called without an active exception`, 134)."""
    root = pristine[0]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    cmds = [[sys.executable, "-m", "cli.main", "episodes", str(root), "--where", "nope == 1"],
            [sys.executable, "-m", "cli.main", "show", str(root), "--frame", "999", "-o", str(root.parent / "x.png")]]

    def once(i):
        return subprocess.run(cmds[i % 2], env=env, capture_output=True, text=True, timeout=300)

    with ThreadPoolExecutor(2) as pool:
        runs = list(pool.map(once, range(30)))
    for i, p in enumerate(runs):
        rec = record("exit", f"error path run {i}", {"rc": p.returncode, "traceback": "Traceback" in p.stderr,
                                                      "error_lines": [ln for ln in p.stderr.splitlines()
                                                                      if ln.startswith("error:")],
                                                      "output": p.stderr})
        assert "terminate called" not in p.stderr, p.stderr
        assert p.returncode == (1 if i % 2 == 0 else 2), (p.returncode, p.stderr)
        assert rec["one_line"] and not rec["traceback"], p.stderr


# ------------------------------------------------------------------------------------ tables (defect 2)
TABLE_CASES = [(name, how) for name in ("index.parquet", "episodes.parquet") for how in ("zero", "truncated")]


@pytest.mark.parametrize("name,how", TABLE_CASES)
@pytest.mark.parametrize("cmd", ["info", "episodes", "validate", "index", "show"])
def test_damaged_table_is_one_line_naming_the_file_and_the_rebuild(fresh, name, how, cmd):
    root, schema, eps = fresh
    p = root / name
    data = p.read_bytes()
    p.write_bytes(b"" if how == "zero" else data[: len(data) // 2])
    args = {"info": ["info", root], "episodes": ["episodes", root], "validate": ["validate", root],
            "index": ["index", root], "show": ["show", root, "-o", root.parent / "f.png"]}[cmd]
    r = invoke(*args)
    if cmd == "validate":  # validate lists problems instead of one error line
        rec = record("tables", f"{how} {name}: {cmd}", {**r, "error_lines": ["problem"]})
        assert not rec["traceback"] and r["rc"] == 1, r["output"]
        assert name in r["output"] and "--rebuild" in r["output"], r["output"]
        return
    rec = record("tables", f"{how} {name}: {cmd}", r)
    refused(rec, r)
    assert name in r["error_lines"][0] and f"drivekit index {root} --rebuild" in r["output"].replace("\n", ""), \
        r["output"]


def test_damaged_table_is_rebuilt_from_the_shards(fresh):
    root, schema, eps = fresh
    (root / "index.parquet").write_bytes(b"")
    r = invoke("index", root, "--rebuild")
    lost, made_up = audit(root, schema, eps)
    rec = record("tables", "zero-byte index.parquet: index --rebuild", r, lost, made_up)
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert (lost, made_up) == (0, 0)
    assert invoke("validate", root)["rc"] == 0


# ------------------------------------------------------------------------------------ chunks (defect 4)
def test_missing_chunk_is_damage_and_repair_makes_nothing_up(fresh):
    """Deleting the one chunk of `speed` (all 27 rows): validate reports it, repair salvages nothing from the
    shard (every episode lies in that chunk) and never writes fill values in its place."""
    root, schema, eps = fresh
    shard = shard_of(root)
    chunk = shard / "speed" / "c" / "0"
    assert chunk.is_file()
    chunk.unlink()
    v = invoke("validate", root)
    rec = record("chunks", "missing speed chunk: validate", {**v, "error_lines": ["problem"]})
    assert v["rc"] == 1 and not rec["traceback"] and "speed" in v["output"] and "missing" in v["output"], v["output"]
    r = invoke("repair", root)
    damaged = {e[0]["episode_id"] for e in eps}  # all three lie in the deleted chunk
    lost, made_up = audit(root, schema, eps, damaged)
    rec = record("chunks", "missing speed chunk: repair", r, lost, made_up)
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert made_up == 0, "repair turned a missing chunk into fill values"
    assert lost == 0
    assert (root / "shards" / ".quarantine" / shard.name).is_dir(), "the damaged original is kept"
    assert "salvaged" not in r["output"].split("quarantined")[0], r["output"]


@pytest.fixture()
def fresh_v1(tmp_path):
    """The pristine episodes written as format v1, whose chunks span several frames of one field."""
    schema = small_schema()
    eps = episodes(schema, 3, 8)
    root = tmp_path / "ds"
    write(root, schema, eps, shard_options={"format_version": 1})
    return root, schema, eps


def test_missing_chunk_of_one_episode_keeps_the_others(fresh_v1):
    """Format v1: bev.masks is chunked every 4 rows: chunk 5 (rows 20..23) lies inside the third episode only.
    (In format v2 a chunk file holds 64 frames of bev.masks, so a missing file costs the frames it covers,
    as test_missing_chunk_is_damage_and_repair_makes_nothing_up checks.)"""
    root, schema, eps = fresh_v1
    (shard_of(root) / "bev.masks" / "c" / "5" / "0" / "0" / "0").unlink()
    assert invoke("validate", root)["rc"] == 1
    r = invoke("repair", root)
    lost, made_up = audit(root, schema, eps, {eps[2][0]["episode_id"]})
    rec = record("chunks", "missing bev chunk of one episode: repair", r, lost, made_up)
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert (lost, made_up) == (0, 0)
    assert open_dataset(root).episodes.num_rows == 2
    assert invoke("validate", root)["rc"] == 0


# ---------------------------------------------------------------------------------- manifest (defect 3)
MANIFEST_CASES = [
    (("schema",), "x", "schema"), (("schema", "config"), "abc", "schema.config"), (("counts",), "abc", "counts"),
    (("fps",), "fast", "fps"), (("format",), 7, "format"), (("schema", "fields"), [1, 2], "schema.fields.0"),
    (("schema", "fields"), None, "schema.fields"), (("format",), "hdf5", "format"),
    (("counts", "frames"), "27", "counts.frames"), (("schema", "config", "cameras", 0, "width"), "64",
                                                    "schema.config.cameras.0.width"),
]


@pytest.mark.parametrize("path,value,where", MANIFEST_CASES, ids=[c[2] + "=" + repr(c[1]) for c in MANIFEST_CASES])
@pytest.mark.parametrize("cmd", ["info", "validate", "show"])
def test_wrong_typed_manifest_member_is_named(fresh, path, value, where, cmd):
    root, schema, eps = fresh
    m = json.loads((root / "dataset.json").read_text())
    t = m
    for k in path[:-1]:
        t = t[k]
    t[path[-1]] = value
    (root / "dataset.json").write_text(json.dumps(m))
    args = {"info": ["info", root], "validate": ["validate", root], "show": ["show", root, "-o", root.parent / "f.png"]}
    r = invoke(*args[cmd])
    rec = record("manifest", f"{where}={value!r}: {cmd}", r)
    refused(rec, r)
    line = r["error_lines"][0] if r["error_lines"] else r["output"]
    assert "dataset.json" in r["output"] and f" {where}:" in r["output"].replace("\n", ""), r["output"]
    assert "ok" not in line.split(":")[-1].split(), line


# --------------------------------------------------------------------------------- arguments (defect 10)
ARG_CASES = [
    ["collect", "--out", "{tmp}/c", "--store-every", "0"], ["collect", "--out", "{tmp}/c", "--episodes", "0"],
    ["collect", "--out", "{tmp}/c", "--max-steps", "0"], ["collect", "--out", "{tmp}/c", "--noise", "-1"],
    ["collect", "--out", "{tmp}/c", "--noise-fraction", "2"], ["collect", "--out", "{tmp}/c", "--workers", "0"],
    ["teacher", "train", "--data", "{root}", "--out", "{tmp}/t", "--epochs", "0"],
    ["featurize", "{root}", "--out", "{tmp}/f", "--teacher", "{tmp}/none.pt", "--threads", "0"],
    ["eval", "--agent", "expert", "--episodes", "0"], ["episodes", "{root}", "--limit", "-1"],
    ["show", "{root}", "-o", "{tmp}"],
    ["episodes", "{root}", "--where", "seed == 99999999999999999999999"],
    ["episodes", "{root}", "--where", "not " * 3000 + "seed == 1"],
    ["episodes", "{root}", "--where", "not " * 1000 + "seed == 1"],
    ["distill", "train", str(ROOT / "configs" / "distill" / "driveadapter.yaml"), "--data", "{root}",
     "--teacher", "{tmp}/none.pt", "--out", "{tmp}/d", "--workers", "-1"],
]


@pytest.mark.parametrize("args", ARG_CASES, ids=lambda a: " ".join(a)[:60])
def test_bad_argument_is_refused_in_one_line(fresh, tmp_path, args):
    root = fresh[0]
    argv = [a.format(root=root, tmp=tmp_path) for a in args]
    r = invoke(*argv)
    # typer's own usage errors print a box; count it as one refusal when it names the option
    usage = r["rc"] == 2 and ("Invalid value" in r["output"] or "is not in the range" in r["output"]
                              or "is a directory" in r["output"])
    rec = record("arguments", " ".join(args)[:60], {**r, "error_lines": r["error_lines"] or (["usage"] if usage else [])})
    refused(rec, r)
    assert not any(p.name in ("c", "t", "f", "d") for p in tmp_path.iterdir()), "a refused command wrote a root"


def test_recipe_with_unknown_or_no_keys_is_named(tmp_path):
    from distill.config import ConfigError, DistillConfig
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    odd = tmp_path / "odd.yaml"
    odd.write_text("base: " + str(ROOT / "configs" / "distill" / "driveadapter.yaml") + "\nlearning_rat: 1\n")
    for p, word in ((empty, "empty"), (odd, "learning_rat")):
        with pytest.raises(ConfigError, match=word):
            DistillConfig.from_yaml(p)
        RESULTS.append({"class": "arguments", "case": f"recipe {p.name}", "rc": 1, "traceback": False,
                        "one_line": True, "frames_lost": 0, "made_up": 0})


# ------------------------------------------------------------------------------------- bad path (defect 11)
def test_double_colon_in_a_local_path_stays_local(tmp_path):
    out = tmp_path / "new::x"
    r = invoke("synth", out, "--episodes", 1, "--frames", 4, "--cameras", 1, "--lidar-points", 16)
    rec = record("bad path", "`::` in a local --out", r)
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert (out / "dataset.json").is_file(), "written somewhere else than the path given"
    assert not (tmp_path / "new").exists(), "fsspec URL chaining wrote to the path before `::`"
    assert invoke("validate", out)["rc"] == 0


def test_url_of_a_filesystem_not_installed_is_one_line():
    r = invoke("info", "nope://bucket/ds")
    rec = record("bad path", "unknown URL protocol", r)
    refused(rec, r)


# ---------------------------------------------------------------------------------- concurrency (defect 6)
def test_second_writer_is_refused_naming_the_holder(fresh):
    """A real second process holds the root's lock: repair and index --rebuild are refused in one line naming
    its pid and host; once it is gone (SIGKILL), its stale lock is taken over."""
    import signal
    import socket
    import time
    root, schema, eps = fresh
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from datatools.store.lock import root_lock\n"
                               "with root_lock(sys.argv[1], 'collect'):\n    print('held', flush=True); time.sleep(600)",
                               str(root)], env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for cmd in (["repair", root], ["index", root, "--rebuild"]):
            r = invoke(*cmd)
            rec = record("concurrency", f"second writer: {cmd[0]}", r)
            refused(rec, r, code=RootLockedError.exit_code)
            assert f"pid {holder.pid} on {socket.gethostname()}" in r["output"] and "collect" in r["output"], r["output"]
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (root / ".drivekit.lock").is_file(), "a killed holder leaves its lock"
    time.sleep(0.1)
    r = invoke("index", root, "--rebuild")
    lost, made_up = audit(root, schema, eps)
    rec = record("concurrency", "stale lock of a killed writer taken over", r, lost, made_up)
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert not (root / ".drivekit.lock").exists(), "the lock is released after the command"
    assert (lost, made_up) == (0, 0)


# ------------------------------------------------------------------------------ data loader workers (defect 8)
class _BadSet:
    """A dataset whose item 3 fails the way a damaged shard does."""

    def __len__(self):
        return 8

    def __getitem__(self, i):
        if i == 3:
            from schemas.errors import CorruptShardError
            raise CorruptShardError("shards/w00.zarr: field 'speed' chunk 0 is missing")
        return i


def test_worker_error_is_one_line_without_the_worker_traceback():
    torch = pytest.importorskip("torch")
    from schemas.errors import CorruptShardError, one_line
    loader = torch.utils.data.DataLoader(_BadSet(), batch_size=2, num_workers=2)
    with pytest.raises(CorruptShardError) as ei:
        list(loader)
    assert "Original Traceback" in str(ei.value)  # what torch hands back
    msg = one_line(ei.value)
    RESULTS.append({"class": "loader workers", "case": "CorruptShardError in a worker", "rc": 4,
                    "traceback": "Traceback" in msg, "one_line": "\n" not in msg, "frames_lost": 0, "made_up": 0})
    assert msg == "shards/w00.zarr: field 'speed' chunk 0 is missing (in data loader worker 1)", msg


# ----------------------------------------------------------------------------------------- NaN (defect 7)
def test_nan_in_training_data_is_named_per_batch(fresh):
    """A NaN written into the stored `speed` of episode 2 (straight into the zarr array, as a bad copy
    would): the training reader refuses the batch naming the field and the episode, workers or not."""
    torch = pytest.importorskip("torch")
    import zarr
    from datatools.read import DriveDataset
    from schemas.errors import FrameValueError, one_line
    root, schema, eps = fresh
    arr = zarr.open_array(shard_of(root) / "speed", mode="r+")
    row = len(eps[0]) + len(eps[1]) + 2  # frame 2 of the third episode
    arr[row] = np.nan
    dd = DriveDataset(root, fields=["speed", "command"])
    for workers in (0, 2):
        loader = dd.loader(batch_size=4, num_workers=workers, shuffle=False)
        with pytest.raises(FrameValueError) as ei:
            list(loader)
        msg = one_line(ei.value)
        RESULTS.append({"class": "NaN", "case": f"NaN speed, {workers} workers", "rc": 1,
                        "traceback": "Traceback" in msg, "one_line": "\n" not in msg, "frames_lost": 0, "made_up": 0})
        assert "'speed'" in msg and eps[2][0]["episode_id"] in msg and "frame 2" in msg, msg
        assert "\n" not in msg


# ---------------------------------------------------------------------------------- file modes (defect 13)
def test_metadata_files_respect_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        root = tmp_path / "ds"
        r = invoke("synth", root, "--episodes", 1, "--frames", 4, "--cameras", 1, "--lidar-points", 16)
        assert r["rc"] == 0, r["output"]
        from distill.checkpoint import save_checkpoint
        save_checkpoint(tmp_path / "c.pt", {"x": 1})
    finally:
        os.umask(old)
    for p in (root / "dataset.json", root / "index.parquet", root / "episodes.parquet", tmp_path / "c.pt"):
        assert p.stat().st_mode & 0o777 == 0o644, (p, oct(p.stat().st_mode))
    RESULTS.append({"class": "file modes", "case": "dataset.json, tables, checkpoint: 0644 under umask 022",
                    "rc": 0, "traceback": False, "one_line": True, "frames_lost": 0, "made_up": 0})


def test_collecting_into_a_root_with_another_config_needs_append(tmp_path):
    """Real highway-env episodes: a second collect with another max_steps is refused naming the difference,
    --append takes it, and the manifest records both runs."""
    import functools
    from datatools.collect import CollectConfig, collect, plan_episodes
    from datatools.sim.expert import RuleBasedExpert
    from schemas import CameraConfig, FrameSchemaConfig
    from schemas.errors import DrivekitError
    small = FrameSchemaConfig(cameras=(CameraConfig("front", width=32, height=24, x=1.5),), lidar_max_points=16,
                              taps=())
    root = tmp_path / "ds"
    first = plan_episodes([("highway", 3)], prefix="a-")
    collect(root, first, CollectConfig(max_steps=10, schema=small), functools.partial(RuleBasedExpert), progress=False)
    second = plan_episodes([("highway", 4)], prefix="b-")
    with pytest.raises(DrivekitError, match=r"max_steps: 10 -> 15.*--append") as ei:
        collect(root, second, CollectConfig(max_steps=15, schema=small), functools.partial(RuleBasedExpert),
                progress=False)
    RESULTS.append({"class": "concurrency", "case": "collect into a root of another config", "rc": 1,
                    "traceback": False, "one_line": "\n" not in str(ei.value), "frames_lost": 0, "made_up": 0})
    assert open_dataset(root).episodes.num_rows == 1, "the refused run wrote nothing"
    collect(root, second, CollectConfig(max_steps=15, schema=small), functools.partial(RuleBasedExpert),
            progress=False, append=True)
    ds = open_dataset(root)
    assert ds.episodes.num_rows == 2
    runs = ds.manifest.collector["runs"]
    assert [r["collector"]["max_steps"] for r in runs] == [10, 15] and [r["episodes_done"] for r in runs] == [1, 1]


# --------------------------------------------------------------------------- foreign shards (defect 13, part)
def test_repair_quarantines_a_shard_of_another_schema(fresh, tmp_path):
    root, schema, eps = fresh
    other_schema = small_schema(lidar_max_points=32)
    other = tmp_path / "other"
    write(other, other_schema, episodes(other_schema, 1, 5, seed=7, prefix="foreign"))
    foreign = shard_of(other)
    shutil.copytree(foreign, root / "shards" / ("w07" + foreign.name[3:]))
    r = invoke("repair", root)
    lost, made_up = audit(root, schema, eps)
    rec = record("chunks", "shard of another schema copied in: repair", r, lost, made_up)
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert "another" in r["output"] or "schema" in r["output"], r["output"]
    assert (lost, made_up) == (0, 0)
    assert not any(e.startswith("foreign") for e in open_dataset(root).episodes["episode_id"].to_pylist())
    assert invoke("validate", root)["rc"] == 0


# --------------------------------------------------------------------------- NaN through `distill train` (7)
# `collection`: tests/conftest.py
def _poison(root: Path, field: str, episode: str, frame: int) -> None:
    """Write NaN into one stored frame of `field`, straight into the zarr array (as a bad copy would)."""
    import zarr
    ds = open_dataset(root)
    row = int(ds.episode_rows(episode)[frame])
    shard, at = ds.index["shard"][row].as_py(), int(ds.index["row"][row].as_py())
    arr = zarr.open_array(root / "shards" / shard / field, mode="r+")
    arr[at] = np.nan


def _nan_run(collection, tmp_path, poisoned: str, *extra) -> tuple[dict, Path]:
    from helpers.training import write_tiny_yaml
    from distill.train import split_episodes
    root = tmp_path / "ds"
    shutil.copytree(collection.root, root)
    ids = open_dataset(root).episodes["episode_id"].to_pylist()
    train_eps, val_eps = split_episodes(ids, 0.4)
    episode = (train_eps if poisoned == "train" else val_eps)[0]
    _poison(root, "measurements", episode, 1)
    out = tmp_path / "run"
    r = invoke("distill", "train", write_tiny_yaml(tmp_path / "tiny.yaml"), "--data", root, "--teacher",
               collection.teacher, "--out", out, "--max-steps", 3, "--val-fraction", 0.4, "--workers", 0,
               "--threads", 1, "--quiet", *extra)
    return {**r, "episode": episode}, out


def test_nan_in_training_data_stops_train_in_one_line_naming_field_and_episode(collection, tmp_path):
    from schemas.errors import NonFiniteValueError
    r, out = _nan_run(collection, tmp_path, "train")
    rec = record("NaN", "NaN measurements in a training episode: distill train", r)
    refused(rec, r, code=NonFiniteValueError.exit_code)
    line = r["error_lines"][0]
    assert "'measurements'" in line and r["episode"] in line and "--nan skip" in line, line
    import re
    assert re.search(r"in the training batch after step \d+ ", line), line
    assert not (out / "best.pt").exists()


@pytest.fixture(scope="module")
def skipped_run(collection, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nan-skip")
    r, out = _nan_run(collection, tmp, "train", "--nan", "skip")
    return r, out, tmp


def test_nan_in_training_data_is_skipped_with_the_flag(skipped_run):
    from distill.checkpoint import load_checkpoint
    from distill.runs import read_metrics
    r, out, _ = skipped_run
    rec = record("NaN", "NaN measurements in a training episode: distill train --nan skip", r)
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert "skipped" in r["output"] and r["episode"] in r["output"].replace("\n", ""), r["output"]
    recs = read_metrics(out / "metrics.jsonl")
    skipped = [x for x in recs if x["split"] == "skipped"]
    trained = [x for x in recs if x["split"] == "train"]
    assert skipped and len(skipped) + len(trained) == 3, recs
    per_epoch = json.loads((out / "summary.json").read_text())["steps_per_epoch"]
    assert all(r["episode"] in x["reason"] and x["epoch"] == (x["step"] - 1) // per_epoch for x in skipped), skipped
    assert all(np.isfinite(x["loss/total"]) for x in trained)
    ck = load_checkpoint(out / "last.pt")
    assert all(torch_finite(v) for v in ck["model"].values()), "NaN reached the weights"


def torch_finite(v) -> bool:
    import torch
    return not v.is_floating_point() or bool(torch.isfinite(v).all())


@pytest.mark.parametrize("policy", ["stop", "skip"])
def test_nan_only_in_validation_never_makes_best(collection, tmp_path, policy):
    import math
    from distill.checkpoint import load_checkpoint
    r, out = _nan_run(collection, tmp_path, "val", "--nan", policy)
    rec = record("NaN", f"NaN measurements in a validation episode: distill train --nan {policy}", r)
    if policy == "stop":
        refused(rec, r, code=9)
        assert "validation" in r["error_lines"][0] and r["episode"] in r["error_lines"][0], r["output"]
        assert not (out / "best.pt").exists(), "a run stopped by NaN validation data wrote best.pt"
        return
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert "0 training and 1 validation batch(es)" in r["output"], r["output"]
    best = load_checkpoint(out / "best.pt")["best_val"]  # from the finite validation batches
    assert best is not None and math.isfinite(best), best


def test_eval_open_refuses_nan_weights_instead_of_printing_nan(collection, skipped_run, tmp_path):
    """A checkpoint whose weights went NaN: eval-open names it in one line, prints no 'nan' table."""
    import torch
    from distill.checkpoint import load_checkpoint, save_checkpoint
    r, out, run_tmp = skipped_run
    assert r["rc"] == 0, r["output"]
    ck = load_checkpoint(out / "last.pt")
    name = next(k for k, v in ck["model"].items() if v.is_floating_point())
    ck["model"][name] = torch.full_like(ck["model"][name], float("nan"))
    ck.pop("path", None)
    save_checkpoint(tmp_path / "poisoned.pt", ck)
    e = invoke("distill", "eval-open", tmp_path / "poisoned.pt", "--data", collection.root, "--all-episodes", "--quiet")
    rec = record("NaN", "NaN weights: distill eval-open", e)
    refused(rec, e, code=9)
    assert name in e["error_lines"][0] and "nan" not in e["output"].replace(str(tmp_path), "").lower().replace("nan/inf", ""), e["output"]
    p = invoke("distill", "eval-open", out, "--data", run_tmp / "ds", "--all-episodes", "--quiet")
    rec = record("NaN", "NaN input frames: distill eval-open", p)
    refused(rec, p, code=9)
    assert r["episode"] in p["error_lines"][0], p["output"]


# ----------------------------------------------------------------------------- disk full, for real (defect 9)
FULL_DISK = r'''
import json, os, shutil, subprocess, sys
full, leave, argv, prep = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3]), json.loads(sys.argv[4])
for src, rel in prep:  # copied onto the small filesystem before it is filled
    shutil.copytree(src, os.path.join(full, rel))
st = os.statvfs(full)
left = st.f_bavail * st.f_frsize - leave
with open(os.path.join(full, ".ballast"), "wb") as f:
    while left > 0:
        n = min(left, 1 << 20)
        f.write(b"\1" * n)
        left -= n
p = subprocess.run([sys.executable, "-m", "cli.main", *argv], capture_output=True, text=True)
files = {os.path.relpath(os.path.join(d, n), full): os.path.getsize(os.path.join(d, n))
         for d, _, names in os.walk(full) for n in names if n != ".ballast"}
print(json.dumps({"rc": p.returncode, "stderr": p.stderr, "stdout": p.stdout, "files": files}))
'''


def on_full_disk(tmp_path: Path, argv: list, leave: int = 0, prep=(), size: str = "16m") -> dict:
    """Run one real command with its output on a private tmpfs of `size` filled up to `leave` free bytes
    (a user + mount namespace: nothing outside the test sees it); returns what the user saw and the files
    left on that filesystem with their sizes."""
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare to mount a small tmpfs")
    full = tmp_path / "full"
    full.mkdir(exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    cmd = ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
           f'mount -t tmpfs -o size={size} tmpfs "$0" && exec "{sys.executable}" -c "$1" "$0" "$2" "$3" "$4"',
           str(full), FULL_DISK, str(leave), json.dumps([str(a) for a in argv]),
           json.dumps([[str(s), r] for s, r in prep])]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, cwd=ROOT)
    if res.returncode != 0 and "mount" in res.stderr.lower() and "{" not in res.stdout:
        pytest.skip(f"cannot mount a private tmpfs here: {res.stderr.strip()[:200]}")
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    out["error_lines"] = [ln for ln in out["stderr"].splitlines() if ln.startswith("error:")]
    out["traceback"] = "Traceback" in out["stderr"]
    out["output"] = out["stderr"] + out["stdout"]
    return out


def _full_disk_refused(cls_case: str, r: dict, command: str) -> None:
    rec = record("disk full", cls_case, r)
    from schemas.errors import StorageFullError
    refused(rec, r, code=StorageFullError.exit_code)
    line = r["error_lines"][0]
    assert f"{command} could not write" in line and "committed shard" not in line, line
    assert "ffmpeg" not in r["output"].lower() or "ffmpeg could not" in line, r["output"]
    empty = [p for p, size in r["files"].items() if size == 0]
    assert not empty, f"left empty files: {empty}"


def test_disk_full_teacher_train_says_what_it_kept_and_leaves_no_empty_metrics(pristine, tmp_path):
    root = pristine[0]
    out = tmp_path / "full" / "t"
    r = on_full_disk(tmp_path, ["teacher", "train", "--data", root, "--out", out, "--epochs", 1, "--quiet"])
    _full_disk_refused("teacher train, no space at all", r, "teacher train")
    assert "nothing was saved yet" in r["error_lines"][0], r["error_lines"]
    assert not any(p.endswith("metrics.jsonl") for p in r["files"]), r["files"]


def test_disk_full_video_leaves_no_mp4_and_no_ffmpeg_lines(pristine, tmp_path):
    root, schema, eps = pristine
    r = on_full_disk(tmp_path, ["video", root, "--episode", eps[0][0]["episode_id"], "-o",
                                tmp_path / "full" / "e.mp4", "--quiet"])
    _full_disk_refused("video, no space at all", r, "video")
    assert not any(p.endswith(".mp4") for p in r["files"]), r["files"]
    assert len(r["output"].strip().splitlines()) == 1, r["output"]


def test_disk_full_featurize_removes_its_half_dataset_and_says_so(pristine, tmp_path):
    root = pristine[0]
    from distill.teacher import RoachNet, save_teacher
    save_teacher(tmp_path / "teacher.pt", RoachNet(pristine[1].layout), pristine[1].layout, {"data": "random"})
    dst = tmp_path / "full" / "f"
    r = on_full_disk(tmp_path, ["featurize", root, "--teacher", tmp_path / "teacher.pt", "--out", dst, "--quiet"],
                     leave=256 << 10)
    _full_disk_refused("featurize, 256 KiB free", r, "featurize")
    assert "removed the unfinished" in r["error_lines"][0] and "untouched" in r["error_lines"][0], r["error_lines"]
    assert not any(p.startswith("f/") or p == "f" for p in r["files"]), r["files"]


def test_disk_full_repair_keeps_every_original(fresh_v1, tmp_path):
    """repair of a dataset whose bev chunk of one episode is gone must salvage the two whole episodes into
    a new shard; with no space for it, it stops saying so and moves nothing. (Format v1, whose bev chunk 5
    lies inside the third episode only; see test_missing_chunk_of_one_episode_keeps_the_others.)"""
    root, schema, eps = fresh_v1
    src = tmp_path / "damaged"
    shutil.copytree(root, src)
    shard = shard_of(src).name
    (src / "shards" / shard / "bev.masks" / "c" / "5" / "0" / "0" / "0").unlink()
    r = on_full_disk(tmp_path, ["repair", tmp_path / "full" / "ds"], prep=[(src, "ds")], leave=64 << 10)
    _full_disk_refused("repair, 64 KiB free", r, "repair")
    assert "every original shard is still" in r["error_lines"][0], r["error_lines"]
    before = {str(p.relative_to(src)) for p in (src / "shards").rglob("*") if p.is_file()}
    after = {p[len("ds/"):] for p in r["files"] if p.startswith("ds/shards/")}
    assert before <= after, before - after
    assert not [p for p in after if "/.tmp-" in "/" + p], after


def test_disk_full_eval_keeps_whole_results_only(tmp_path):
    r = on_full_disk(tmp_path, ["eval", "--agent", "expert", "--episodes", 1, "--max-steps", 5, "--out",
                                tmp_path / "full" / "e", "--quiet"])
    _full_disk_refused("eval, no space at all", r, "eval")
    assert "kept 0 whole per-episode result(s)" in r["error_lines"][0], r["error_lines"]


# ------------------------------------------------------------------------------- MCAP (defect 13, part)
@pytest.fixture(scope="module")
def pristine_mcap(pristine, tmp_path_factory):
    root, schema, eps = pristine
    dst = tmp_path_factory.mktemp("faults-mcap") / "ds"
    write(dst, schema, eps, fmt="mcap")
    return dst, schema, eps


def test_index_rebuild_on_a_truncated_mcap_says_what_it_left_out_and_repair_keeps_the_rest(pristine_mcap, tmp_path):
    root, schema, eps = pristine_mcap
    dst = tmp_path / "ds"
    shutil.copytree(root, dst)
    shard = shard_of(dst)
    data = shard.read_bytes()
    shard.write_bytes(data[: int(len(data) * 0.7)])  # the third episode's frames and the footer are cut
    r = invoke("index", dst, "--rebuild")
    rec = record("MCAP", "truncated MCAP shard: index --rebuild", r)
    refused(rec, r, code=4)
    assert shard.name in r["error_lines"][0] and f"drivekit repair {dst}" in r["error_lines"][0], r["output"]
    r = invoke("repair", dst)
    lost, made_up = audit(dst, schema, eps, {eps[2][0]["episode_id"]})
    rec = record("MCAP", "truncated MCAP shard: repair", r, lost, made_up)
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert (lost, made_up) == (0, 0)
    assert open_dataset(dst).episodes.num_rows == 2
    assert invoke("validate", dst)["rc"] == 0


def _nan_shard_copy(root: Path, schema, field: str, episode: str, frame: int) -> None:
    """Rewrite the dataset's one shard with NaN in one value, through the shard writer itself (a bad copy
    that bypassed the writers' checks, e.g. another tool's)."""
    from datatools.store.formats import FORMATS, format_of, open_shard
    from datatools.store.transfer import copy_episode
    shard = shard_of(root)
    tmp = root / "shards-new"
    tmp.mkdir()
    with open_shard(shard, schema) as reader:
        w = FORMATS[format_of(shard.name)].writer(tmp, shard.name, schema)
        if hasattr(w, "_validate"):  # the MCAP writer checks each frame itself: this copy bypasses it
            w._validate = lambda frame: None
        for rec in reader.episodes:
            def poison(vals, rec=rec):  # an episode is one copy block here (under 64 frames)
                if rec.meta.episode_id == episode:
                    vals = {**vals, field: np.array(vals[field], copy=True)}
                    vals[field][frame] = np.nan
                return vals
            copy_episode(reader, rec, w, schema, transform=poison)
        w.commit()
    shutil.rmtree(shard) if shard.is_dir() else shard.unlink()
    shutil.move(str(tmp / shard.name), str(shard))
    tmp.rmdir()


FIELD_NAN = "lidar.points"  # a tensor in both formats (MCAP's JSON scalars cannot even hold a NaN)


@pytest.mark.parametrize("src_fmt,to", [("zarr", "mcap"), ("mcap", "zarr")])
def test_convert_refuses_nan_the_same_way_in_both_directions(pristine, pristine_mcap, tmp_path, src_fmt, to):
    root, schema, eps = pristine if src_fmt == "zarr" else pristine_mcap
    src = tmp_path / "src"
    shutil.copytree(root, src)
    victim = eps[1][0]["episode_id"]
    _nan_shard_copy(src, schema, FIELD_NAN, victim, 3)
    r = invoke("convert", src, tmp_path / "dst", "--to", to)
    rec = record("MCAP", f"NaN {FIELD_NAN}: convert {src_fmt} -> {to}", r)
    refused(rec, r)
    line = r["error_lines"][0]
    assert repr(FIELD_NAN) in line and victim in line and "frame 3" in line, line


# --------------------------------------------------------------------------- kill: convert (defect 13, part)
def test_killed_convert_is_marked_incomplete_and_resumes(pristine, tmp_path):
    """A real SIGKILL of `drivekit convert` after its first shard committed: the destination says it is
    incomplete (validate, and repair does not hide it), and `convert --resume` finishes it with every frame."""
    import signal
    import time
    schema = pristine[1]
    eps = episodes(schema, 8, 8, seed=3)
    src = tmp_path / "src"
    write(src, schema, eps, max_shard_frames=8)  # one episode per shard: 8 shards to convert
    dst = tmp_path / "dst"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "cli.main", "convert", str(src), str(dst), "--to", "mcap", "--quiet"],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and p.poll() is None:
        shards = dst / "shards"
        if shards.is_dir() and any(n.suffix == ".mcap" and not n.name.startswith(".") for n in shards.iterdir()):
            break
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL, "the convert ended before it could be killed mid-way"
    v = invoke("validate", dst)
    rec = record("kill", "SIGKILL of convert after one shard: validate", {**v, "error_lines": ["problem"]})
    assert v["rc"] == 1 and not rec["traceback"] and "interrupted convert" in v["output"], v["output"]
    assert "--resume" in v["output"]
    invoke("repair", dst)
    v = invoke("validate", dst)
    assert v["rc"] == 1 and "interrupted convert" in v["output"], "repair hid that the convert is incomplete"
    r = invoke("convert", src, dst, "--to", "mcap", "--resume")
    lost, made_up = audit(dst, schema, eps)
    rec = record("kill", "SIGKILL of convert: convert --resume", r, lost, made_up)
    assert r["rc"] == 0 and not rec["traceback"], r["output"]
    assert (lost, made_up) == (0, 0) and open_dataset(dst).episodes.num_rows == 8
    assert invoke("validate", dst)["rc"] == 0


# ---------------------------------------------------------------------------------------------- checkpoints
CKPT_CASES = ["zero", "truncated", "garbage", "pickled", "other format"]


@pytest.mark.parametrize("how", CKPT_CASES)
@pytest.mark.parametrize("cmd", ["eval-open", "teacher --init"])
def test_damaged_checkpoint_is_one_line(pristine, tmp_path, how, cmd):
    import io
    import torch
    root = pristine[0]
    p = tmp_path / "c.pt"
    buf = io.BytesIO()
    torch.save({"format": "drivekit.distill-checkpoint", "version": 1, "weights": torch.zeros(64)}, buf)
    good = buf.getvalue()
    if how == "zero":
        p.write_bytes(b"")
    elif how == "truncated":
        p.write_bytes(good[: len(good) // 2])
    elif how == "garbage":
        p.write_bytes(os.urandom(2048))
    elif how == "pickled":
        torch.save({"x": _BadSet()}, p)  # an arbitrary object: weights_only refuses to unpickle it
    else:
        torch.save({"format": "something else", "x": 1}, p)
    args = (["distill", "eval-open", p, "--data", root, "--quiet"] if cmd == "eval-open" else
            ["teacher", "train", "--data", root, "--out", tmp_path / "t.pt", "--init", p, "--quiet"])
    r = invoke(*args)
    rec = record("checkpoints", f"{how} checkpoint: {cmd}", r)
    refused(rec, r)
    assert str(p) in r["error_lines"][0].replace("\n", ""), r["output"]
    assert not (tmp_path / "t.pt").exists()


# ------------------------------------------------------------------- a foreign shard under a shard's name (12)
@pytest.fixture(scope="module", params=["zarr", "mcap"])
def train_and_eval(request, tmp_path_factory):
    """Two real collections with the same config (so the same frame schema): a "train" and an "eval" one. Driven
    in this process (the collector's own runner and writer, no worker processes to start: highway and merge share
    one env family)."""
    from datatools.collect import CollectConfig, EpisodeRunner, plan_episodes
    from datatools.sim.expert import RuleBasedExpert
    from datatools.store.writer import DatasetWriter, finalize_dataset
    from schemas import CameraConfig, FrameSchemaConfig
    small = FrameSchemaConfig(cameras=(CameraConfig("front", width=32, height=24, x=1.5),), lidar_max_points=16,
                              taps=())
    base = tmp_path_factory.mktemp(f"foreign-{request.param}")
    cfg = CollectConfig(max_steps=8, schema=small)
    runner = EpisodeRunner(cfg, RuleBasedExpert())
    for name, seeds in (("train", [("highway", 3), ("merge", 4)]), ("eval", [("highway", 11)])):
        with DatasetWriter(base / name, runner.schema, format=request.param, max_shard_frames=1,
                           fps=10.0 / cfg.store_every, collector=cfg.to_dict(), finalize_on_close=False) as w:
            for plan in plan_episodes(seeds, prefix=f"{name}-"):
                runner.run(plan, w)
        finalize_dataset(base / name)
    return base, request.param


def test_a_foreign_shard_under_an_existing_name_is_reported_and_quarantined(train_and_eval, tmp_path):
    from schemas.errors import CorruptShardError
    base, fmt = train_and_eval
    root = tmp_path / "train"
    shutil.copytree(base / "train", root)
    train_ids = set(open_dataset(root).episodes["episode_id"].to_pylist())
    ds = open_dataset(root)
    victim = ds.shard_names[0]  # the shard of global frame 0
    victim_eps = set(ds.episodes.filter(pc_equal(ds.episodes["shard"], victim))["episode_id"].to_pylist())
    foreign = next(p for p in (base / "eval" / "shards").iterdir() if not p.name.startswith("."))
    target = root / "shards" / victim
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    shutil.copytree(foreign, target) if foreign.is_dir() else shutil.copy(foreign, target)

    r = invoke("validate", root)
    lines = [ln for ln in r["output"].splitlines() if victim in ln]
    # validate's answer is its report: one line of it names the foreign shard (as the other damage cases count it)
    rec = record("tables", f"foreign {fmt} shard under an existing name: validate", {**r, "error_lines": lines})
    assert r["rc"] != 0 and not rec["traceback"], r["output"]
    assert len(lines) == 1 and "another dataset" in lines[0], r["output"]

    for args, what in (((("show", root, "--frame", 0, "-o", tmp_path / "f.png")), "show"), (("info", root), "info")):
        r = invoke(*args)
        rec = record("tables", f"foreign {fmt} shard under an existing name: {what}", r)
        assert not rec["traceback"], r["output"]
        if what == "show":  # frame 0 is in the foreign shard: refused, never drawn under the old episode id
            refused(rec, r, code=CorruptShardError.exit_code)
            assert victim in r["error_lines"][0] and "repair" in r["error_lines"][0], r["output"]
            assert not (tmp_path / "f.png").exists()

    r = invoke("repair", root)
    assert r["rc"] == 0 and not r["traceback"], r["output"]
    assert victim in r["output"] and "another dataset" in r["output"], r["output"]
    ds = open_dataset(root)
    have = set(ds.episodes["episode_id"].to_pylist())
    rec = record("tables", f"foreign {fmt} shard under an existing name: repair", r,
                 made_up=len(have - train_ids))
    assert have == train_ids - victim_eps, "repair adopted or dropped episodes"  # never the eval episodes
    assert (root / "shards" / ".quarantine" / victim).exists()
    assert invoke("validate", root)["rc"] == 0


def pc_equal(col, value):
    import pyarrow.compute as pc
    return pc.equal(col, value)


def test_shards_carry_the_dataset_id_and_schema_hash(train_and_eval):
    """Both writers record the manifest's dataset_id and frame-schema hash; the two datasets' ids differ."""
    from datatools.store.formats import open_shard
    from datatools.store.identity import schema_sha256, shard_identity
    base, fmt = train_and_eval
    ids = []
    for name in ("train", "eval"):
        m = open_dataset(base / name).manifest
        assert m.dataset_id and len(m.dataset_id) == 32
        ids.append(m.dataset_id)
        for p in sorted((base / name / "shards").iterdir()):
            with open_shard(p, m.frame_schema) as r:
                assert shard_identity(r) == {"dataset_id": m.dataset_id, "schema_sha256": schema_sha256(m.schema)}
    assert ids[0] != ids[1]
