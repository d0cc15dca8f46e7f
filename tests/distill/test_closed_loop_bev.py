"""The closed-loop BEV probe: the student's segmentation scored against the live ground truth, in real episodes."""

import numpy as np
import torch
from typer.testing import CliRunner

from cli.main import app
from datatools.bev import to_segmentation
from datatools.collect import CollectConfig, EpisodeRunner, NullSink, plan_episodes, sensor_only
from distill.agent import DistillAgent
from distill.closed_loop_bev import BevProbe, evaluate_closed_loop_bev
from distill.evaluate import EVAL_STORE_EVERY
from distill.runs import torch_threads
from datatools.sim.benchmarks import load_benchmark
from distill.train import train

from helpers.training import tiny_config

FAST = dict(workers=0, threads=1, progress=False, val_fraction=0.0)


def test_the_probe_sums_what_the_agent_segments_against_the_ground_truth(run_dir, observations):
    probe = BevProbe(run_dir, driver="constant")
    probe.reset(11)
    driven = [probe.act(o).native for o in observations]
    # the constant driver drives, not the agent
    np.testing.assert_allclose(driven, [[0.3, 0.0]] * len(observations))
    # the same agent, fed the sensor-only view directly; its segmentation summed against to_segmentation(obs.bev)
    agent = DistillAgent(run_dir)
    agent.reset(11)
    k = len(probe.classes)
    inter, union, target = np.zeros(k, np.int64), np.zeros(k, np.int64), np.zeros(k, np.int64)
    for o in observations:
        agent.act(sensor_only(o))
        p = (agent.last_seg_logits[0].sigmoid() > 0.5).numpy().reshape(k, -1)
        t = to_segmentation(o.bev, agent.layout).reshape(k, -1)
        inter += (p & t).sum(1)
        union += (p | t).sum(1)
        target += t.sum(1)
    got = probe.episode_extras()
    assert got["bev_steps"] == len(observations)
    np.testing.assert_array_equal(got["bev_inter"], inter)
    np.testing.assert_array_equal(got["bev_union"], union)
    np.testing.assert_array_equal(got["bev_target"], target)
    assert target.sum() > 0  # the road is in every frame
    # reset starts the next episode's sums from zero
    probe.reset(12)
    assert probe.episode_extras()["bev_steps"] == 0 and sum(probe.episode_extras()["bev_union"]) == 0


def test_a_perfect_segmentation_scores_one_and_the_agent_sees_no_ground_truth(run_dir, observations, monkeypatch):
    probe = BevProbe(run_dir)
    act = probe.agent.act
    seen = []

    def perfect(obs):
        seen.append((obs.bev, obs.scene))
        out = act(obs)
        truth = to_segmentation(observations[len(seen) - 1].bev, probe.layout)
        probe.agent.last_seg_logits = torch.from_numpy(np.where(truth, 10.0, -10.0))[None]
        return out

    monkeypatch.setattr(probe.agent, "act", perfect)
    probe.reset(11)
    for o in observations:
        probe.act(o)
    assert all(b is None and s is None for b, s in seen), "the agent was handed privileged state"
    e = probe.episode_extras()
    present = np.asarray(e["bev_target"]) > 0
    np.testing.assert_array_equal(np.asarray(e["bev_inter"])[present], np.asarray(e["bev_union"])[present])
    np.testing.assert_array_equal(np.asarray(e["bev_union"])[~present], 0)


def test_self_driving_probe_drives_the_evaluations_episodes(run_dir, tmp_path):
    res = evaluate_closed_loop_bev(run_dir, episodes=2, max_steps=12, workers=1, out=tmp_path / "bev",
                                   progress=False)
    # the evaluation's own loop (its config, its episode plans, one thread as in its workers), in this process
    agent = DistillAgent(run_dir)
    cfg = CollectConfig(store_every=EVAL_STORE_EVERY, max_steps=12, use_rule=False, sensors=True,
                        schema=agent.schema.config.with_(taps=()))
    plans = plan_episodes(load_benchmark("default").split("eval"), 2, prefix="default-eval-")
    with torch_threads(1):
        ev = sorted((p.episode_id, EpisodeRunner(cfg, agent).run(p, NullSink())) for p in plans)
    # the probe changes nothing about the driving: same episodes, same outcomes, same steps, same progress
    assert [(e["episode_id"], e["outcome"], e["num_steps"]) for e in res.episodes] == \
        [(i, o.outcome, o.num_steps) for i, o in ev]
    np.testing.assert_allclose([e["route_completion"] for e in res.episodes],
                               [o.route_completion for _, o in ev], atol=1e-6)
    assert res.overall["steps"] == sum(o.num_steps for _, o in ev)
    iou = res.overall["iou"]
    assert iou["road"] is not None and 0.0 <= iou["road"] <= 1.0
    assert all(v is None or 0.0 <= v <= 1.0 for v in iou.values())
    assert (tmp_path / "bev" / "closed_loop_bev.json").is_file()
    assert "| all | 2 |" in (tmp_path / "bev" / "closed_loop_bev.md").read_text()


def test_bad_input_gives_one_clear_line(collection, run_dir, tmp_path):
    runner = CliRunner()
    bc = tmp_path / "bc"
    train(tiny_config("bc_student", epochs=1), collection.root, collection.teacher, bc, max_steps=1, **FAST)
    # the README's exit codes: 2 a recipe that cannot do this, 1 an unknown agent (as `drivekit eval`), 7 not found
    for args, words, code in (([str(bc)], "predicts no BEV", 2),
                              ([str(run_dir), "--driver", "nobody"], "unknown agent", 1),
                              ([str(tmp_path / "nothing")], "no distillation checkpoint", 7)):
        r = runner.invoke(app, ["distill", "eval-bev", *args, "--episodes", "1", "--quiet"])
        errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
        assert r.exit_code == code and len(errors) == 1 and words in errors[0], r.output
        assert "Traceback" not in r.output
