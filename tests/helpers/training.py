"""Shared by the training, agent and DDP tests: a small real collection driven by a random teacher, tiny recipes.

The collection is real: highway-env episodes through the collector (sensors, BEV, the safety rule, teacher taps)
into Zarr shards. It is written once per pytest session (under the session's base temp folder) and reused;
tests take it as the `collection` fixture of tests/conftest.py.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from datatools.collect import CollectConfig, EpisodeRunner, plan_episodes
from datatools.store.writer import DatasetWriter, finalize_dataset
from distill.config import DistillConfig, load_yaml_with_base
from distill.runs import torch_threads
from distill.teacher import RoachNet, save_teacher
from distill.teacher.policy import TeacherPolicy
from schemas import ALL_TAPS, CameraConfig, FrameSchema, FrameSchemaConfig, configs_dir

SMALL = FrameSchemaConfig(cameras=(CameraConfig("front", width=64, height=48, x=1.5),
                                   CameraConfig("back", width=64, height=48, x=-1.6, yaw_deg=180.0)),
                          lidar_max_points=512, taps=ALL_TAPS)
EPISODES = [("highway", 3), ("merge", 4)]

# channel counts small enough for ~0.5 s CPU steps; every module of the recipe is still there
TINY = {"batch_size": 4, "optim": {"lr": 1e-3},
        "student": {"lidar_channels": 8, "camera_channels": 8, "raw_channels": 8},
        "adapter": {"raw_stack_channels": [4, 4, 8, 8, 8, 8], "raw_proj_dim": 64, "head_hidden": 32}}


@dataclass
class Collection:
    root: Path
    teacher: Path
    schema: FrameSchema
    frames: int


def tiny_config(recipe: str = "driveadapter", **over) -> DistillConfig:
    d = load_yaml_with_base(configs_dir() / "distill" / f"{recipe}.yaml")
    for k, v in {**TINY, **over}.items():
        d[k] = {**d[k], **v} if isinstance(v, dict) and isinstance(d.get(k), dict) else v
    return DistillConfig.from_dict(d, source=f"tiny {recipe}")


def write_tiny_yaml(path: Path, recipe: str = "driveadapter", **over) -> Path:
    import yaml

    path.write_text(yaml.safe_dump({"base": str(configs_dir() / "distill" / f"{recipe}.yaml"), **TINY, **over}))
    return path


def random_teacher(path: Path, seed: int = 0) -> str:
    schema = FrameSchema(SMALL)
    torch.manual_seed(seed)
    return save_teacher(path, RoachNet(schema.layout), schema.layout, {"data": f"random init, seed {seed}"})


def collect_small(root: Path, teacher: Path, episodes=EPISODES) -> int:
    """Drive `episodes` with the teacher + the safety rule, in this process, into Zarr shards; frames written."""
    from schemas.manifest import read_manifest
    from distill.teacher import checkpoint_sha256

    cfg = CollectConfig(schema=SMALL, max_steps=60)
    with torch_threads(None):  # TeacherPolicy(num_threads=1) sets it process-wide: give it back after
        runner = EpisodeRunner(cfg, TeacherPolicy(teacher, num_threads=1))
        with DatasetWriter(root, runner.schema, format="zarr", teacher_sha256=checkpoint_sha256(teacher),
                           fps=10.0 / cfg.store_every, collector=cfg.to_dict(), finalize_on_close=False) as w:
            for plan in plan_episodes(episodes):
                runner.run(plan, w)
    finalize_dataset(root)
    return int(read_manifest(root).counts["frames"])


def shared_collection(tmp_path_factory) -> Collection:
    base = tmp_path_factory.getbasetemp() / "distill-collection"
    done = base / "DONE"
    if not done.exists():
        base.mkdir(exist_ok=True)
        random_teacher(base / "teacher.pt")
        frames = collect_small(base / "ds", base / "teacher.pt")
        done.write_text(str(frames))
    return Collection(base / "ds", base / "teacher.pt", FrameSchema(SMALL), int(done.read_text()))


class ObservationRecorder:
    """A privileged constant policy (0.3 throttle, straight) that keeps every observation it is handed, so
    tests can hand the full or the sensor-only form of real observations to an agent."""

    privileged = True
    name = "recorder"

    def __init__(self):
        from datatools.collect.baselines import ConstantPolicy

        self._policy = ConstantPolicy(0.3, 0.0)
        self.observations = []

    def reset(self, seed):
        self._policy.reset(seed)

    def act(self, obs):
        self.observations.append(obs)
        return self._policy.act(obs)


def recorded_observations(scenario: str = "merge", seed: int = 11, steps: int = 8) -> list:
    """Real observations of one episode (sensors at every step: store_every=1), no rule."""
    from datatools.collect import NullSink

    rec = ObservationRecorder()
    EpisodeRunner(CollectConfig(schema=SMALL.with_(taps=()), max_steps=steps, store_every=1, use_rule=False), rec) \
        .run(plan_episodes([(scenario, seed)])[0], NullSink())
    return rec.observations
