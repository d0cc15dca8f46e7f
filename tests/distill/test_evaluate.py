"""Closed-loop evaluation: sensor-only agents never see a privileged field; episodes are scored."""
import numpy as np

from schemas import FrameSchema
from datatools.sim.policy import Observation, PolicyOutput
from distill.evaluate import evaluate_policy, markdown_table


class SpyAgent:
    """A sensor-only agent that records what reaches it and fails loudly on any privileged input."""

    privileged = False
    name = "spy"

    def reset(self, seed):
        pass

    def act(self, obs: Observation) -> PolicyOutput:
        privileged = {f.name for f in FrameSchema().fields.values() if f.privileged}
        assert obs.bev is None, "the BEV reached a sensor-only agent"
        assert obs.scene is None, "the scene state reached a sensor-only agent"
        leaked = privileged & set(obs.sensors)
        assert not leaked, f"privileged fields reached a sensor-only agent: {leaked}"
        assert "camera.front.image" in obs.sensors and "lidar.points" in obs.sensors
        assert "route.waypoints" in obs.sensors  # navigation is not privileged
        return PolicyOutput(native=np.array([0.3, 0.0], np.float32))


class PrivilegedSpy(SpyAgent):
    privileged = True
    name = "privileged-spy"

    def act(self, obs):
        assert obs.bev is not None and obs.scene is not None
        return PolicyOutput(native=np.array([0.3, 0.0], np.float32))


def test_sensor_only_agent_gets_no_privileged_field(tmp_path):
    res = evaluate_policy(SpyAgent, "smoke", "eval", use_rule=False, episodes=2, max_steps=12, progress=False,
                          out_dir=tmp_path, videos=1)
    assert not res.failures, res.failures  # an assertion inside act() would show up as a failed episode
    # the video's drive goes through the same masking (an assertion in act() would raise here)
    assert len(res.videos) == 1 and res.videos[0]["same_as_eval"], res.videos
    assert (tmp_path / "videos" / f"{res.episodes[0].episode_id}.mp4").stat().st_size > 0
    assert res.summary["episodes"] == 2
    assert all(0.0 <= e.route_completion <= 1.0 for e in res.episodes)
    assert (tmp_path / "summary.json").exists() and (tmp_path / "summary.md").exists()
    assert "| spy |" in markdown_table([res])


def test_privileged_agent_gets_bev_and_scene():
    res = evaluate_policy(PrivilegedSpy, "smoke", "eval", use_rule=True, episodes=1, max_steps=8, progress=False)
    assert not res.failures and res.summary["episodes"] == 1


def test_cli_eval_writes_videos_and_a_table(tmp_path):
    import json

    from typer.testing import CliRunner

    from cli.main import app
    r = CliRunner().invoke(app, ["eval", "--agent", "expert", "--benchmark", "smoke", "--episodes", "2",
                                 "--max-steps", "15", "--videos", "1", "--out", str(tmp_path), "--quiet"])
    assert r.exit_code == 0, r.output
    vids = json.loads((tmp_path / "expert" / "videos" / "videos.json").read_text())
    assert len(vids) == 1 and vids[0]["same_as_eval"] and vids[0]["frames"] > 1
    assert "video " in r.output and (tmp_path / "results.md").exists()
    bad = CliRunner().invoke(app, ["eval", "--agent", "expert", "--videos", "-1", "--out", str(tmp_path)])
    assert bad.exit_code == 2 and "--videos" in bad.output and "Traceback" not in bad.output  # click's usage error
    assert bad.exception is None or isinstance(bad.exception, SystemExit)
    # a known failure: one line naming what is wrong, the error's documented exit code, nothing written
    from datatools.sim.benchmarks import BenchmarkError

    unknown = CliRunner().invoke(app, ["eval", "--agent", "expert", "--benchmark", "no-such-bench", "--episodes", "1",
                                       "--out", str(tmp_path / "never"), "--quiet"])
    assert unknown.exit_code == BenchmarkError.exit_code != 0, unknown.output
    assert "Traceback" not in unknown.output and len(unknown.output.strip().splitlines()) == 1
    assert "unknown benchmark 'no-such-bench'" in unknown.output and "smoke" in unknown.output
    assert not (tmp_path / "never" / "results.md").exists()
