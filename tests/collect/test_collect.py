"""Real collections with highway-env: both formats, SIGKILL + --resume, two workers, the override flag."""
import functools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from schemas import FrameSchemaConfig, CameraConfig
from datatools.collect import CollectConfig, collect, plan_episodes
from datatools.collect.baselines import ConstantPolicy
from datatools.sim.expert import RuleBasedExpert
from datatools.store import open_dataset, validate_dataset

from helpers import ROOT

SMALL = FrameSchemaConfig(cameras=(CameraConfig("front", width=64, height=48, x=1.5),
                                   CameraConfig("back", width=64, height=48, x=-1.6, yaw_deg=180.0)),
                          lidar_max_points=512, taps=())


def small_cfg(**kw) -> CollectConfig:
    return CollectConfig(max_steps=kw.pop("max_steps", 25), schema=SMALL, **kw)


@pytest.mark.parametrize("fmt", ["zarr", "mcap"])
def test_two_episode_collection_validates(tmp_path, fmt):
    plans = plan_episodes([("highway", 3), ("merge", 4)])
    s = collect(tmp_path / "ds", plans, small_cfg(), functools.partial(RuleBasedExpert), fmt=fmt, workers=1,
                progress=False)
    assert s.done == 2 and s.failed == 0
    rep = validate_dataset(tmp_path / "ds")
    assert rep.ok, rep.problems
    ds = open_dataset(tmp_path / "ds")
    assert sorted(ds.episodes["episode_id"].to_pylist()) == sorted(p.episode_id for p in plans)
    # 25 policy steps stored every 5th: steps 0, 5, 10, 15, 20
    assert ds.index.num_rows == 10
    steps = ds.read_field("step", np.arange(ds.index.num_rows))
    assert sorted(set(int(x) for x in steps)) == [0, 5, 10, 15, 20]
    fr = ds.read_frame(1)
    assert fr["bev.masks"].shape == (15, 192, 192) and fr["bev.masks"][0].any()  # road is drawn
    assert fr["camera.front.image"].shape == (48, 64, 3)
    assert int(fr["lidar.num_points"]) > 0
    assert ds.manifest.collector["store_every"] == 5


def test_override_flag_exactly_where_rule_changed_action(tmp_path):
    # full throttle into traffic: the rule must fire and brake on some frames, never on others
    plans = plan_episodes([("highway-dense", 5)])
    collect(tmp_path / "ds", plans, small_cfg(max_steps=120, store_every=1),
            functools.partial(ConstantPolicy, 1.0, 0.0), workers=1, progress=False)
    ds = open_dataset(tmp_path / "ds")
    rows = np.arange(ds.index.num_rows)
    f = ds.read_fields(["rule_override", "rule_id", "action.teacher", "action.final", "action.final_native",
                        "action.teacher_native"], rows)
    changed = ~np.isclose(f["action.teacher"], f["action.final"], atol=1e-6).all(axis=1)
    assert f["rule_override"].any(), "the rule never fired on a full-throttle run into dense traffic"
    assert not f["rule_override"].all()
    np.testing.assert_array_equal(f["rule_override"], changed)
    over = f["rule_override"]
    assert (f["rule_id"][over] > 0).all()
    # when the rule fires: throttle 0, brake 1, steer x 0.5 (docs/reference.md#safety-rule)
    np.testing.assert_allclose(f["action.final"][over][:, 0], 0.0)
    np.testing.assert_allclose(f["action.final"][over][:, 2], 1.0)
    np.testing.assert_allclose(f["action.final"][over][:, 1], 0.5 * f["action.teacher"][over][:, 1], atol=1e-6)


def test_two_workers_disjoint_ids_consistent_index(tmp_path):
    plans = plan_episodes([("highway", 1), ("highway", 2), ("merge", 3), ("merge", 4)])
    s = collect(tmp_path / "ds", plans, small_cfg(max_steps=15), functools.partial(RuleBasedExpert), workers=2,
                progress=False)
    assert s.done == 4
    ds = open_dataset(tmp_path / "ds")
    ids = ds.episodes["episode_id"].to_pylist()
    assert len(ids) == len(set(ids)) == 4
    workers = set(ds.episodes["worker"].to_pylist())
    assert len(workers) >= 2  # each worker wrote its own shards
    shards_by_ep = {}
    for eid, shard in zip(ds.index["episode_id"].to_pylist(), ds.index["shard"].to_pylist()):
        shards_by_ep.setdefault(eid, set()).add(shard)
    assert all(len(v) == 1 for v in shards_by_ep.values())  # no episode split across shards
    assert validate_dataset(tmp_path / "ds").ok


def test_sigkill_then_resume_gives_exactly_the_planned_episodes(tmp_path):
    root = tmp_path / "ds"
    cmd = [sys.executable, "-m", "cli.main", "collect", "--out", str(root), "--benchmark", "smoke",
           "--split", "train", "--episodes", "4", "--max-steps", "40", "--store-every", "2",
           "--shard-frames", "1", "--lidar-points", "512", "--quiet", "--workers", "1"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    shards = root / "shards"
    deadline = time.time() + 120
    # kill once at least one episode is committed and another one is being written
    while time.time() < deadline and proc.poll() is None:
        names = [p.name for p in shards.iterdir()] if shards.exists() else []
        committed = [n for n in names if not n.startswith(".")]
        temps = [n for n in names if n.startswith(".tmp-")]
        if committed and temps:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the collector ended before it could be killed: " + proc.stderr.read().decode()[-500:]
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert any(n.startswith(".tmp-") for n in os.listdir(shards))
    r = subprocess.run(cmd + ["--resume"], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    ds = open_dataset(root)
    ids = ds.episodes["episode_id"].to_pylist()
    planned = [p.episode_id for p in plan_episodes(__import__("datatools.sim.benchmarks", fromlist=["x"])
                                                   .load_benchmark("smoke").split("train"), 4, prefix="smoke-train-")]
    assert sorted(ids) == sorted(planned)  # no duplicate, no missing episode
    assert not any(n.startswith(".tmp-") for n in os.listdir(shards))
    assert validate_dataset(root).ok


class KillOnceExpert(RuleBasedExpert):
    """The expert, except that the first process to drive (no marker file yet) SIGKILLs itself mid-episode."""

    def __init__(self, marker: str):
        super().__init__()
        self.marker, self.steps = marker, 0

    def act(self, obs):
        self.steps += 1
        if self.steps == 5 and not os.path.exists(self.marker):
            Path(self.marker).write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return super().act(obs)


def _episode_arrays(root) -> dict:
    ds = open_dataset(root)
    out = {}
    for eid in ds.episodes["episode_id"].to_pylist():
        rows = ds.episode_rows(eid)
        out[eid] = {k: np.asarray(v) for k, v in ds.read_fields(list(ds.schema.names), rows).items()}
    return out


def test_ray_backend_writes_what_the_process_backend_writes_and_retries_a_killed_worker(tmp_path):
    ray = pytest.importorskip("ray")  # the `ray` extra; CI installs it
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # Ray workers cannot import a test module
    plans = plan_episodes([("highway", 11), ("merge", 12)])
    marker = tmp_path / "killed.pid"
    local = collect(tmp_path / "local", plans, small_cfg(max_steps=10), functools.partial(RuleBasedExpert),
                    workers=2, progress=False)
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        s = collect(tmp_path / "ray", plans, small_cfg(max_steps=10),
                    functools.partial(KillOnceExpert, str(marker)), workers=2, progress=False, backend="ray")
    finally:
        ray.shutdown()
    assert marker.exists()  # one Ray worker really died mid-episode; Ray ran its task again
    assert s.done == local.done == 2
    assert validate_dataset(tmp_path / "ray").ok
    a, b = _episode_arrays(tmp_path / "local"), _episode_arrays(tmp_path / "ray")
    assert sorted(a) == sorted(b) == sorted(p.episode_id for p in plans)
    for eid in a:
        assert a[eid].keys() == b[eid].keys()
        for k in a[eid]:
            if k == "t_unix_ns" or k.endswith("wall_ns"):
                continue
            np.testing.assert_array_equal(a[eid][k], b[eid][k], err_msg=f"{eid} {k}")

def _lag1(x: np.ndarray) -> float:
    x = x - x.mean()
    return float((x[1:] * x[:-1]).mean() / (x * x).mean())


@pytest.mark.parametrize("tau", [0.0, 1.0])
def test_action_noise_has_its_spread_and_its_correlation_time(tmp_path, tau):
    # the expert corrects the drift, so the episode lasts; every step is stored
    plans = plan_episodes([("highway", 3)])
    collect(tmp_path / "ds", plans, small_cfg(max_steps=120, store_every=1, noise_std=0.05,
                                              noise_episode_fraction=1.0, noise_correlation_s=tau),
            functools.partial(RuleBasedExpert), workers=1, progress=False)
    ds = open_dataset(tmp_path / "ds")
    f = ds.read_fields(["action.noise", "action.final_native", "step"], np.arange(ds.index.num_rows))
    noise = np.asarray(f["action.noise"], np.float64)
    assert len(noise) >= 100 and np.all(np.diff(f["step"]) == 1)
    # the marginal spread is noise_std either way (a 1 s OU process over 12 s: a loose band)
    assert 0.025 < noise.std() < 0.075, noise.std()
    lag1 = min(_lag1(noise[:, 0]), _lag1(noise[:, 1]))
    if tau == 0.0:
        assert abs(_lag1(noise[:, 0])) < 0.3 and abs(_lag1(noise[:, 1])) < 0.3
    else:  # exp(-1 / (10 Hz x 1 s)) = 0.905
        assert lag1 > 0.75, lag1
    recorded = open_dataset(tmp_path / "ds").manifest.collector
    assert recorded.get("noise_correlation_s") == (tau or None)


def test_tasks_keep_one_family_each_and_let_two_workers_even_out_a_long_family():
    from datatools.collect import split_by_family

    plans = plan_episodes([("highway", s) for s in range(6)] + [("merge", s) for s in range(6)])
    one = split_by_family(plans, 1)
    assert sorted(len(t) for t in one) == [6, 6]  # one worker: one process per family
    two = split_by_family(plans, 2)
    for tasks in (one, two):
        assert all(len({p.family for p in t}) == 1 for t in tasks)
        assert sorted(p.episode_id for t in tasks for p in t) == sorted(p.episode_id for p in plans)
    # two workers: four chunks of 3, so each worker drives half the highway episodes (twice as long as merge's)
    # instead of one worker all six
    assert [len(t) for t in two] == [3, 3, 3, 3]
    assert [t[0].family for t in two][:2] == ["highway", "highway"]
