"""Closed-loop evaluation: sensor-only agents never see a privileged field; episodes are scored."""
import numpy as np

from schemas import FrameSchema
from datatools.collect.policy import Observation, PolicyOutput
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
                          out_dir=tmp_path)
    assert not res.failures, res.failures  # an assertion inside act() would show up as a failed episode
    assert res.summary["episodes"] == 2
    assert all(0.0 <= e.route_completion <= 1.0 for e in res.episodes)
    assert (tmp_path / "summary.json").exists() and (tmp_path / "summary.md").exists()
    assert "| spy |" in markdown_table([res])


def test_privileged_agent_gets_bev_and_scene():
    res = evaluate_policy(PrivilegedSpy, "smoke", "eval", use_rule=True, episodes=1, max_steps=8, progress=False)
    assert not res.failures and res.summary["episodes"] == 1
