"""End to end: highway-env -> sensors, BEV, teacher features -> Zarr shards -> DriveDataset -> one training step."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from datatools.bev.rasterize import BevHistory, rasterize_bev
from datatools.bev.segmentation import to_segmentation
from datatools.read.dataset import DriveDataset
from datatools.sensors import SensorSuite
from datatools.sim.scenarios import make_scenario
from datatools.store.base import EpisodeMeta, EpisodeOutcome
from datatools.store.writer import DatasetWriter
from distill.config import DistillConfig
from distill.losses import distill_loss
from distill.model import build_distill_model
from distill.teacher import RoachNet, check_teacher_matches, save_teacher
from distill.teacher.policy import TeacherPolicy
from datatools.sim.policy import Observation
from schemas import FrameSchema, FrameSchemaConfig
from schemas.actions import native_to_triple
from schemas.synthetic import synthetic_frame

STEPS_PER_FRAME = 5
CONFIG = FrameSchemaConfig(lidar_max_points=4096)


def drive_episode(writer, schema, policy, episode_id: str, seed: int, frames: int) -> None:
    sim = make_scenario("highway", seed=seed)
    scene = sim.reset()
    suite = SensorSuite(schema.config, seed=seed)
    hist = BevHistory(schema.layout)
    prev = np.zeros(3, np.float32)
    writer.begin_episode(EpisodeMeta(episode_id, "highway", seed, policy=policy.name))
    for step in range(frames * STEPS_PER_FRAME):
        hist.push(scene)
        sensors = suite.read(scene, prev)
        bev = rasterize_bev(scene, hist, schema.layout)
        out = policy.act(Observation(measurements=sensors["measurements"], command=scene.command,
                                     target_point=scene.target_point, bev=bev, scene=scene))
        if step % STEPS_PER_FRAME == 0:
            frame = synthetic_frame(schema, episode_id, step, seed=seed)  # fills the fields this test ignores
            frame.update(sensors)
            frame.update({f"teacher.{t}": v for t, v in out.taps.items()})
            frame.update({"step": np.int64(step), "t_ns": np.int64(scene.t_ns), "bev.masks": bev,
                          "ego.pose": scene.ego.pose, "ego.velocity": np.array([scene.ego.vx, scene.ego.vy], np.float32),
                          "teacher.alpha": out.alpha, "teacher.beta": out.beta, "teacher.value": np.float32(out.value),
                          "rule_override": np.bool_(step % (2 * STEPS_PER_FRAME) == 0)})
            writer.write_frame(frame)
        prev = native_to_triple(out.native)
        scene = sim.step(out.native)
    sim.close()
    writer.end_episode(EpisodeOutcome("running", 0.1, frames * STEPS_PER_FRAME))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    schema = FrameSchema(CONFIG)
    torch.manual_seed(0)
    teacher = RoachNet(schema.layout)
    ckpt = root.parent / "teacher.pt"
    sha = save_teacher(ckpt, teacher, schema.layout, {"data": "random init"})
    policy = TeacherPolicy(ckpt, expected_layout=schema.layout)
    with DatasetWriter(root, schema, format="zarr", teacher_sha256=sha) as w:
        for i in range(2):
            drive_episode(w, schema, policy, f"hw-{i}", seed=10 + i, frames=3)
    return root, ckpt, schema


def test_a_training_step_from_real_shards(dataset):
    root, ckpt, schema = dataset
    check_teacher_matches(ckpt, root)
    cfg = DistillConfig()
    cfg = replace(cfg, student=replace(cfg.student, lidar_channels=8, camera_channels=8, raw_channels=8),
                  adapter=replace(cfg.adapter, raw_stack_channels=(4, 4, 8, 8, 8, 8), raw_proj_dim=64))
    teacher = TeacherPolicy(ckpt).model
    model = build_distill_model(cfg, teacher, schema).train()
    targets = [f"teacher.{t}" for t in schema.config.taps] + ["teacher.alpha", "teacher.beta", "rule_override",
                                                                 "measurements", "bev.masks"]
    ds = DriveDataset(root, fields=model.student.fields + targets, history=model.student.history_request())
    assert len(ds) == 6
    batch = ds.read_batch([1, 2, 4])  # frames with a real previous frame, and one more
    inputs = {k: batch[k] for k in model.student.fields}
    # the route is navigation input, drawn by the rasteriser into the BEV's route channel
    inputs.update(measurements=batch["measurements"], route_mask=batch["bev.masks"][:, schema.layout.route_channel])
    batch["seg_target"] = to_segmentation(batch["bev.masks"], schema.layout)
    # teacher features were stored as float16 and come back float32, matching what the teacher computes now
    with torch.no_grad():
        live = teacher(batch["bev.masks"], batch["measurements"], return_taps=True)["taps"]
    torch.testing.assert_close(batch["teacher.cnn3"], live["cnn3"], rtol=2e-3, atol=2e-3)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    terms = distill_loss(model(inputs), batch, cfg)
    assert set(terms) == {"align", "action", "seg", "total"} and torch.isfinite(terms["total"])
    opt.zero_grad()
    terms["total"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
    before = model.student.fuse[0][0].weight.detach().clone()
    opt.step()
    assert not torch.equal(before, model.student.fuse[0][0].weight)
    assert all(p.grad is None for p in teacher.parameters())
