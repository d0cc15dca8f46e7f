import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from datatools.bev.rasterize import BevHistory, rasterize_bev
from datatools.bev.segmentation import to_segmentation
from datatools.sensors import SensorSuite, camera_to_ego
from datatools.sim.scenarios import make_scenario
from datatools.sim.state import world_to_ego
from distill.config import StudentConfig
from distill.losses import bev_seg_loss
from distill.student import (BevGrid, StudentBEV, check_sensor_only, previous_pose_from_odometry, seg_to_teacher_bev,
                             student_fields, warp_bev)
from distill.student.camera import IPMLift, LiftSplat
from distill.student.lidar import PillarLidarEncoder
from distill.student.model import collate_windows
from schemas import CameraConfig, FrameSchema, FrameSchemaConfig
from schemas.errors import SchemaError

CFG = FrameSchemaConfig(camera_semantic=True)  # semantic labels only to check geometry; the student never reads them
SCHEMA = FrameSchema(CFG)
LAYOUT = SCHEMA.layout
GRID = BevGrid.for_layout(LAYOUT, 0.4)
STEPS_PER_FRAME = 5  # sim at 10 Hz, frames stored at 2 Hz


@pytest.fixture(scope="module")
def episode():
    """A real roundabout run: sensors, the rasterised BEV and the true pose for 12 policy steps."""
    sim = make_scenario("roundabout", seed=3)
    scene = sim.reset()
    suite = SensorSuite(CFG, seed=0)
    hist = BevHistory(LAYOUT)
    frames = []
    for _ in range(2 * STEPS_PER_FRAME + 2):
        hist.push(scene)
        fr = suite.read(scene, (0.0, 0.0, 0.0))
        fr.update({"bev.masks": rasterize_bev(scene, hist, LAYOUT), "ego.pose": scene.ego.pose,
                   "ego.velocity": np.array([scene.ego.vx, scene.ego.vy], np.float32), "t_ns": np.int64(scene.t_ns)})
        frames.append(fr)
        scene = sim.step([0.2, 0.3])  # a left turn: odometry must handle yaw and slip
    sim.close()
    return frames


@pytest.fixture(scope="module")
def window(episode):
    """Two windows [-1, 0] at 2 Hz, as a reader would give them (the reset frame, whose gyro reads 0, left out)."""
    a, b, c = episode[1], episode[1 + STEPS_PER_FRAME], episode[1 + 2 * STEPS_PER_FRAME]
    return [[a, b], [b, c]]


def small_student_config(**kw) -> StudentConfig:
    return replace(StudentConfig(lidar_channels=8, camera_channels=8, raw_channels=8), **kw)


def test_student_reads_only_sensor_fields():
    names = student_fields(SCHEMA)
    assert names and not any(SCHEMA[n].privileged for n in names)
    assert "bev.masks" not in names and "ego.pose" not in names and not any(n.endswith(".semantic") for n in names)
    for privileged in ("bev.masks", "ego.pose", "camera.front.semantic", "action.expert"):
        with pytest.raises(SchemaError, match="sensor fields only"):
            check_sensor_only(SCHEMA, names + [privileged])
    student = StudentBEV(small_student_config(), SCHEMA)
    assert student.fields == names
    hist = student.history_request()
    assert hist["lidar.points"] == [-1, 0] and hist["t_ns"] == [-1, 0] and "camera.front.intrinsics" not in hist
    with pytest.raises(SchemaError, match="does not declare"):
        student._get({"bev.masks": np.zeros((1, 15, 192, 192), np.uint8)}, "bev.masks")


def test_odometry_is_exact_for_straight_driving_and_a_circular_turn():
    straight = previous_pose_from_odometry(torch.tensor([[[10.0, 0.0], [10.0, 0.0]]]), torch.zeros(1, 2),
                                           torch.tensor([0.5]))
    torch.testing.assert_close(straight, torch.tensor([[-5.0, 0.0, 0.0]]))
    # constant turn of radius r at speed v, no slip: the previous pose lies on the circle centred at (0, r)
    v, r, dt = 8.0, 20.0, 0.5
    w = v / r
    pose = previous_pose_from_odometry(torch.tensor([[[v, 0.0], [v, 0.0]]]), torch.full((1, 2), w),
                                       torch.tensor([dt]))[0]
    th = w * dt
    exact = torch.tensor([-r * math.sin(th), r * (1 - math.cos(th)), -th])
    # the chord is v dt instead of 2 r sin(th / 2): a relative error of th^2 / 24
    torch.testing.assert_close(pose, exact.float(), atol=v * dt * th ** 2 / 20, rtol=0)


def test_odometry_follows_the_simulated_ego(episode):
    a, b = episode[1], episode[1 + STEPS_PER_FRAME]
    dt = (b["t_ns"] - a["t_ns"]) * 1e-9
    pose = previous_pose_from_odometry(torch.from_numpy(np.stack([a["ego.velocity"], b["ego.velocity"]]))[None],
                                       torch.tensor([[a["imu.gyro"][2], b["imu.gyro"][2]]]), torch.tensor([dt]))[0]
    true_xy = world_to_ego(a["ego.pose"][:2], *b["ego.pose"])
    true_yaw = a["ego.pose"][2] - b["ego.pose"][2]
    assert abs(true_yaw) > 0.1  # the ego really turned
    assert np.hypot(*(pose[:2].numpy() - true_xy)) < 0.3
    assert abs(pose[2].item() - true_yaw) < 0.02


def test_warp_moves_a_feature_by_the_ego_motion():
    feat = torch.zeros(1, 1, GRID.rows, GRID.cols)
    p_prev = torch.tensor([10.2, 3.0])  # a cell centre of the previous frame
    feat.view(-1)[GRID.cell_index(p_prev[:1], p_prev[1:])] = 1.0
    pose = torch.tensor([[-4.0, 0.8, math.radians(12.0)]])  # previous ego in the current frame
    c, s = math.cos(pose[0, 2]), math.sin(pose[0, 2])
    p_cur = torch.tensor([c * p_prev[0] - s * p_prev[1], s * p_prev[0] + c * p_prev[1]]) + pose[0, :2]
    warped = warp_bev(feat, pose, GRID)
    peak = warped.view(-1).argmax()
    assert peak == GRID.cell_index(p_cur[:1], p_cur[1:])[0]
    assert 0.2 < warped.sum() < 1.8  # bilinear resampling keeps the mass roughly


def test_lidar_pillars_land_on_the_rasterised_vehicles(episode):
    fr = episode[-1]
    enc = PillarLidarEncoder(GRID, channels=4, sweeps=1)
    pts = torch.from_numpy(fr["lidar.points"])[None, None]
    n = int(fr["lidar.num_points"])
    bev = enc.scatter(pts, torch.tensor([[n]]), None)[0]
    occupancy = torch.expm1(bev[-1])
    valid = fr["lidar.points"][:n]
    inside = GRID.cell_index(torch.from_numpy(valid[:, 0]), torch.from_numpy(valid[:, 1])) >= 0
    assert occupancy.sum().round() == inside.sum()  # every point in the grid counted once, padding never
    # points above the road hit vehicles: their cells lie on the rasteriser's vehicle boxes
    high = valid[valid[:, 2] > 0.5]
    cells = GRID.cell_index(torch.from_numpy(high[:, 0]), torch.from_numpy(high[:, 1])).numpy()
    cells = cells[cells >= 0]
    assert len(np.unique(cells)) >= 5
    vehicles = fr["bev.masks"][LAYOUT.channel_index("vehicle.t-1")].reshape(96, 2, 96, 2).max(axis=(1, 3)) > 0
    vehicles = cv2.dilate(vehicles.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert vehicles.reshape(-1)[cells].mean() > 0.9
    fewer = enc.scatter(pts, torch.tensor([[n // 2]]), None)[0]
    assert torch.expm1(fewer[-1]).sum() < occupancy.sum()


def test_lidar_history_sweep_is_moved_into_the_current_frame():
    enc = PillarLidarEncoder(GRID, channels=4, sweeps=2)
    pose = torch.tensor([[-5.0, 0.4, math.radians(-8.0)]])
    landmark_cur = torch.tensor([12.3, -2.1])
    c, s = math.cos(-pose[0, 2]), math.sin(-pose[0, 2])
    d = landmark_cur - pose[0, :2]
    landmark_prev = torch.tensor([c * d[0] - s * d[1], s * d[0] + c * d[1]])
    pts = torch.zeros(1, 2, 3, 5)
    pts[0, 0, 0, :2], pts[0, 1, 0, :2] = landmark_prev, landmark_cur
    bev = enc.scatter(pts, torch.tensor([[1, 1]]), pose)[0]
    occ_prev, occ_cur = bev[-2].view(-1), bev[-1].view(-1)
    cell = GRID.cell_index(landmark_cur[:1], landmark_cur[1:])[0]
    assert occ_prev[cell] > 0 and occ_cur[cell] > 0 and occ_prev.sum() == occ_cur.sum()


def test_ipm_grid_matches_a_pinhole_projection():
    cam = CameraConfig("front", x=1.5, y=0.0, z=2.5, yaw_deg=0.0)
    k, e, d = cam.intrinsics(), camera_to_ego(cam), np.zeros(5, np.float32)
    geo = IPMLift(GRID, 4, 4, (0.0,))._build(k, e, d, (cam.height, cam.width)).numpy()
    r, c = 30, 40  # a cell ahead and to the left on the ground
    x, y = GRID.cell_centres[r, c].tolist()
    # camera axes: x right = -y_ego, y down = -z_ego, z forward = x_ego
    pc = np.array([-(y - cam.y), cam.z, x - cam.x])
    u, v = k[0, 0] * pc[0] / pc[2] + k[0, 2], k[1, 1] * pc[1] / pc[2] + k[1, 2]
    expected = [(2 * u + 1) / cam.width - 1, (2 * v + 1) / cam.height - 1]
    np.testing.assert_allclose(geo[r, c, :2], expected, atol=1e-4)
    assert geo[r, c, 2] == 1.0
    behind = GRID.cell_index(torch.tensor([-5.0]), torch.tensor([0.0]))[0]
    assert geo.reshape(-1, 3)[behind, 2] == 0.0  # behind the front camera: not visible


def test_ipm_sees_the_road_where_the_bev_has_road(episode):
    fr = episode[-1]
    road = fr["bev.masks"][0].reshape(96, 2, 96, 2).max(axis=(1, 3)) > 0
    lift = IPMLift(GRID, 4, 4, (0.0,))
    seen = agree = 0
    for cam in CFG.cameras:
        p = f"camera.{cam.name}"
        geo = lift._build(fr[p + ".intrinsics"], fr[p + ".extrinsics"], fr[p + ".distortion"], (cam.height, cam.width))
        labels = torch.from_numpy(fr[p + ".semantic"].astype(np.float32))[None, None]
        sampled = F.grid_sample(labels, geo[None, ..., :2], mode="nearest", align_corners=False)[0, 0].numpy()
        vis = geo[..., 2].numpy() > 0
        on_road = (sampled == 2) | (sampled == 3)  # road or lane marking
        seen += vis.sum()
        agree += (on_road == road)[vis].sum()
    assert seen > 0.3 * road.size and agree / seen > 0.9


def test_lift_splat_puts_each_depth_bin_on_its_ray():
    cam = CameraConfig("front", x=1.5, y=0.0, z=2.5, yaw_deg=0.0)
    k, e, d = cam.intrinsics(), camera_to_ego(cam), np.zeros(5, np.float32)
    lss = LiftSplat(GRID, 4, stride=4, depth_bins=5, depth_m=(4.0, 20.0))
    idx = lss._build(k, e, d, (cam.height, cam.width))
    assert idx.shape == (5, cam.height // 4, cam.width // 4)
    i, j = 10, 25  # a feature pixel; its centre in image pixels
    u, v = (j + 0.5) * 4 - 0.5, (i + 0.5) * 4 - 0.5
    for b, depth in enumerate(np.linspace(4.0, 20.0, 5)):
        x = cam.x + depth
        y = -(u - k[0, 2]) / k[0, 0] * depth
        assert idx[b, i, j] == GRID.cell_index(torch.tensor([x]), torch.tensor([y]))[0]


@pytest.mark.parametrize("kw", [dict(), dict(camera_lift="lss", margin_m=1.6), dict(use_cameras=False),
                                dict(use_lidar=False, history=False)], ids=["default", "lss-margin", "lidar", "cameras"])
def test_student_forward_on_real_sensors(window, kw):
    torch.manual_seed(0)
    student = StudentBEV(small_student_config(**kw), SCHEMA).train()
    inputs = collate_windows(window, student.fields)
    out = student(inputs)
    assert out["seg_logits"].shape == (2, len(LAYOUT.seg_classes()), 192, 192)
    assert out["raw_feature"].shape == (2, 8, 192, 192)
    target = to_segmentation(torch.from_numpy(np.stack([w[-1]["bev.masks"] for w in window])), LAYOUT)
    bev_seg_loss(out["seg_logits"], target).backward()
    if student.lidar is not None:
        assert student.lidar.point_net[0].weight.grad.abs().sum() > 0
    if student.camera_lift is not None:
        assert student.camera_lift.encoder.net[0][0].weight.grad.abs().sum() > 0
    # one frame only (the first of an episode): still runs
    one = {k: v[:, -1:] for k, v in inputs.items()}
    assert student(one)["seg_logits"].shape[0] == 2


def test_history_changes_the_camera_feature(window):
    torch.manual_seed(0)
    student = StudentBEV(small_student_config(use_lidar=False), SCHEMA).eval()
    inputs = collate_windows(window, student.fields)
    with torch.no_grad():
        a = student(inputs)["raw_feature"]
        older = dict(inputs)
        older["camera.front.image"] = torch.flip(inputs["camera.front.image"], dims=[1])  # other past image
        b = student(older)["raw_feature"]
    assert not torch.allclose(a, b)


def test_predicted_classes_merge_back_to_the_teacher_input(window):
    bev = torch.from_numpy(np.stack([w[-1]["bev.masks"] for w in window]))
    route = bev[:, LAYOUT.route_channel]
    seg = to_segmentation(bev, LAYOUT)
    logits = torch.where(seg, 8.0, -8.0).requires_grad_(True)
    merged = seg_to_teacher_bev(logits, route, LAYOUT)
    torch.testing.assert_close(merged, bev.float() / 255.0)
    assert (bev[:, 2] == 120).any()  # broken lane markings come back as 120 / 255
    merged.sum().backward()  # straight-through: the soft merge's gradient
    assert logits.grad.abs().sum() > 0
    # where no gradient can flow back, the hard masks alone: the same values, exactly, and no graph
    soft_logits = logits.detach() * 0.3  # probabilities away from 0 and 1: the soft merge differs from the hard
    with torch.no_grad():
        plain = seg_to_teacher_bev(soft_logits, route, LAYOUT)
    detached = seg_to_teacher_bev(soft_logits.requires_grad_(True), route, LAYOUT, straight_through=False)
    st = seg_to_teacher_bev(soft_logits, route, LAYOUT)
    assert torch.equal(plain, detached) and not detached.requires_grad and st.requires_grad
    torch.testing.assert_close(plain, st.detach(), rtol=0, atol=1e-6)
