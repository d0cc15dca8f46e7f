"""DistillAgent: a trained checkpoint drives real highway-env episodes from sensors only."""
from pathlib import Path

import numpy as np
import pytest
import torch

from datatools.collect import CollectConfig, EpisodeRunner, Observation, plan_episodes, sensor_only
from datatools.sim.policy import Policy
from datatools.read import DriveDataset
from datatools.store.writer import DatasetWriter, finalize_dataset
from distill.agent import DistillAgent
from distill.checkpoint import DistillCheckpointError
from distill.config import ConfigError
from distill.inputs import TrainCollate, input_fields, model_inputs
from distill.train import train
from schemas import configs_dir
from schemas.errors import FrameValueError

from helpers.training import SMALL, tiny_config

FAST = dict(workers=0, threads=1, progress=False, val_fraction=0.0)
RECIPES = sorted(p.stem for p in (configs_dir() / "distill").glob("*.yaml"))
# one recipe per code path of the agent (what feeds the teacher, which adapters, raw feature); the others only
# change loss switches or freezing and run under `-m slow`
DEFAULT_RECIPES = {"driveadapter", "bc_student", "student_frozen_teacher", "target_cnn4", "target_latent",
                   "adapters_late", "wo_raw_bev_feature"}


class SensorOnlyGuard:
    """Hands the agent observations whose privileged parts raise when touched, and records its actions."""

    def __init__(self, agent):
        self.agent, self.name, self.privileged = agent, agent.name, False
        self.actions = []

    def reset(self, seed):
        self.agent.reset(seed)

    def act(self, obs):
        out = self.agent.act(GuardedObservation(obs.measurements, obs.command, obs.target_point,
                                                sensors=obs.sensors))
        self.actions.append(out.native)
        return out


class GuardedObservation(Observation):
    def __getattribute__(self, name):
        if name in ("bev", "scene"):
            raise AssertionError(f"a sensor-only agent read obs.{name}")
        return super().__getattribute__(name)


def test_the_agent_drives_a_real_episode_without_privileged_input(run_dir, tmp_path):
    agent = DistillAgent(run_dir)
    assert isinstance(agent, Policy) and agent.privileged is False
    assert agent.history_steps == 5  # 2 Hz stored frames, 10 Hz closed loop: the frame 0.5 s back
    guard = SensorOnlyGuard(agent)
    # the training data's codec (JPEG at its quality): the agent saw its cameras through that codec, so the
    # stored images decode to the exact pixels it saw
    cfg = CollectConfig(schema=SMALL.with_(taps=()), max_steps=30)
    runner = EpisodeRunner(cfg, guard)
    with DatasetWriter(tmp_path / "drive", runner.schema, format="zarr", fps=2.0, finalize_on_close=False) as w:
        outcome = runner.run(plan_episodes([("highway", 7)])[0], w)
    finalize_dataset(tmp_path / "drive")
    acts = np.array(guard.actions)
    assert outcome.num_steps == len(acts) > 10
    assert np.isfinite(acts).all() and (np.abs(acts) <= 1).all() and len(np.unique(acts.round(6), axis=0)) > 1

    # the collector stored the agent's Beta at 2 Hz: the model run offline on the stored frames, with the
    # training reader's [-1, 0] history, gives the same Beta, so the agent's own history is the stored one
    model = agent.model
    fields = input_fields(model.student.fields)
    ds = DriveDataset(tmp_path / "drive", fields=fields + ["teacher.alpha", "teacher.beta"],
                      history=model.student.history_request())
    batch = TrainCollate(agent.layout, fields + ["teacher.alpha", "teacher.beta"])(
        ds.__getitems__(list(range(len(ds)))))
    with torch.no_grad():
        out = model(model_inputs(batch, model.student.fields))
    assert len(ds) >= 3
    torch.testing.assert_close(out["alpha"], batch["teacher.alpha"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out["beta"], batch["teacher.beta"], rtol=1e-4, atol=1e-4)


def test_the_student_sees_its_cameras_through_the_codec_of_its_training_data(run_dir, observations):
    from datatools.store.images import decode_image, encode_image
    obs = sensor_only(observations[-1])
    stored, raw = DistillAgent(run_dir), DistillAgent(run_dir, stored_codecs=False)
    cams = [n for n in stored.fields if n.endswith(".image")]
    assert cams and all(stored.schema[n].codec == "jpeg" for n in cams)
    q = stored.schema.config.jpeg_quality
    for name in cams:
        pixels = np.asarray(obs.sensors[name])
        seen = stored._sensor_frame(obs)[name]
        assert np.array_equal(seen, decode_image(encode_image(pixels, "jpeg", q), pixels.shape))
        assert not np.array_equal(seen, pixels)  # JPEG is lossy: the round trip is what training read
        assert np.array_equal(raw._sensor_frame(obs)[name], pixels)


def test_the_oracle_bev_variant_feeds_the_ground_truth_bev_to_the_teacher(run_dir, observations):
    predicted, oracle = DistillAgent(run_dir), DistillAgent(run_dir, use_predicted_bev=False)
    assert predicted.privileged is False and oracle.privileged is True
    seen = {}
    for name, agent in (("predicted", predicted), ("oracle", oracle)):
        agent.model.teacher.conv_blocks[0].register_forward_pre_hook(lambda m, a, name=name: seen.__setitem__(name, a[0]))
    obs = observations[-1]
    predicted.act(sensor_only(obs))
    oracle.act(obs)
    truth = torch.from_numpy(obs.bev).float()[None] / 255
    torch.testing.assert_close(seen["oracle"], truth)
    assert not torch.allclose(seen["predicted"], truth)  # the student's BEV of a 4-step run is not the truth
    with pytest.raises(FrameValueError, match="obs.bev"):
        oracle.act(sensor_only(obs))


@pytest.mark.parametrize("recipe", [pytest.param(r, marks=() if r in DEFAULT_RECIPES else pytest.mark.slow)
                                    for r in RECIPES])
def test_every_recipe_trains_a_step_and_drives(recipe, collection, observations, tmp_path):
    train(tiny_config(recipe), collection.root, collection.teacher, tmp_path / "run", max_steps=1, **FAST)
    agent = DistillAgent(tmp_path / "run" / "last.pt")
    assert agent.config.name == recipe
    agent.reset(0)
    outs = [agent.act(sensor_only(o)) for o in observations]
    native = np.array([o.native for o in outs])
    assert native.shape == (len(observations), 2) and np.isfinite(native).all() and (np.abs(native) <= 1).all()
    assert all((o.alpha > 0).all() and (o.beta > 0).all() for o in outs)
    if agent.config.target != "bev":
        with pytest.raises(ConfigError, match="target: bev"):
            DistillAgent(tmp_path / "run", use_predicted_bev=False)


def test_bad_input_gives_one_clear_line(run_dir, observations, tmp_path):
    agent = DistillAgent(run_dir)
    obs = sensor_only(observations[0])
    obs.sensors = {k: v for k, v in obs.sensors.items() if k != "route.waypoints"}
    with pytest.raises(FrameValueError, match="route.waypoints"):
        agent.act(obs)
    obs = sensor_only(observations[0])
    obs.sensors = {k: v for k, v in obs.sensors.items() if k != "lidar.points"}
    with pytest.raises(FrameValueError, match="lidar.points"):
        agent.act(obs)
    with pytest.raises(DistillCheckpointError, match="no distillation checkpoint"):
        DistillAgent(tmp_path / "nothing-here")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DistillCheckpointError, match="not a readable"):
        DistillAgent(tmp_path / "junk.pt")


def test_a_runs_hash_without_loading_it_is_the_agents(run_dir):
    from distill.checkpoint import agent_sha256

    agent = DistillAgent(run_dir)
    assert agent_sha256(run_dir) == agent.sha256 == agent_sha256(agent.path)
    assert agent_sha256(Path(run_dir) / "last.pt") != "" and len(agent.sha256) == 64
