import math

import numpy as np
import pytest

from schemas import FrameSchema, FrameSchemaConfig
from schemas.errors import DrivekitError, FrameValueError
from datatools.bev.synthetic_scene import busy_highway_scene, make_actors, make_scene, straight_road
from datatools.sensors import (EgoSensorNoise, EgoSensors, Lidar, LidarConfig, SensorSuite, default_cameras,
                               ego_motion, gear, measurements, stack_sweeps)
from datatools.sensors.lidar import REFLECTIVITY_PAINT, REFLECTIVITY_ROAD

ROAD = straight_road(lanes=3)


def box(aid, x, y, yaw=0.0, length=4.0, width=2.0, height=1.5):
    return (aid, 0, x, y, yaw, length, width, height, 0.0, 0.0)


def above_ground(pts, z=0.05):
    return pts[pts[:, 2] > z]


def test_lidar_hits_a_box_face_at_its_known_range():
    lidar = Lidar(LidarConfig(horizontal_res_deg=0.5))
    ahead = lidar.sweep(make_scene(ROAD, (0, 0, 0), make_actors([box(1, 20.0, 0.0)])))
    face = above_ground(ahead)
    face = face[(np.abs(face[:, 1]) < 0.9) & (face[:, 2] < 1.45)]
    assert len(face) > 10 and np.allclose(face[:, 0], 18.0, atol=1e-4)  # rear face of a 4 m box centred at 20 m
    # a box turned 90 deg to the left side: its near long side is at y = 12 - 2 = 10
    side = above_ground(lidar.sweep(make_scene(ROAD, (0, 0, 0), make_actors([box(2, 0.0, 12.0, yaw=math.pi / 2)]))))
    side = side[(np.abs(side[:, 0]) < 0.9) & (side[:, 2] < 1.45)]
    assert len(side) > 5 and np.allclose(side[:, 1], 10.0, atol=1e-4)
    # the same box seen from an ego that is itself moved and turned: the hit is still in the ego frame
    moved = make_scene(ROAD, (100.0, -4.0, math.pi / 2), make_actors([box(3, 100.0, 16.0, yaw=math.pi / 2)]))
    face = above_ground(lidar.sweep(moved))
    face = face[(np.abs(face[:, 1]) < 0.9) & (face[:, 2] < 1.45)]
    assert len(face) > 10 and np.allclose(face[:, 0], 18.0, atol=1e-4)


def test_lidar_ground_range_rings_and_intensity():
    cfg = LidarConfig(horizontal_res_deg=1.0, range_m=50.0)
    lidar = Lidar(cfg)
    pts = lidar.sweep(make_scene(ROAD, (0.0, -4.0, 0.0)))
    assert len(pts) > 0 and np.allclose(pts[:, 2], 0.0, atol=1e-5)  # nothing but ground
    rng = np.linalg.norm(pts[:, :3] - np.asarray(cfg.mount), axis=1)
    assert rng.max() <= 50.0 + 1e-4 and rng.min() > 2.5
    assert pts[:, 4].min() >= 0 and pts[:, 4].max() < 64 and np.all(pts[:, 4] == np.round(pts[:, 4]))
    # the lowest ring lands at 2.5 / tan(20 deg) = 6.87 m
    low = pts[pts[:, 4] == 0]
    assert np.allclose(np.hypot(low[:, 0], low[:, 1]), 2.5 / math.tan(math.radians(20)), atol=1e-3)
    assert not (pts[:, 4] > 40).any()  # upward rings hit nothing
    assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0
    # paint returns brighter than asphalt at the same ring: the solid edge line at ego y = +6
    ring = pts[pts[:, 4] == 5]
    paint = ring[np.abs(ring[:, 1] - 6.0) < 0.15]
    asphalt = ring[np.abs(ring[:, 1]) < 1.0]
    assert len(paint) and len(asphalt)
    assert paint[:, 3].mean() > 2 * asphalt[:, 3].mean()
    assert abs(asphalt[:, 3].mean() / REFLECTIVITY_ROAD - paint[:, 3].mean() / REFLECTIVITY_PAINT) < 0.1


def test_lidar_box_occludes_the_ground_behind_it():
    lidar = Lidar(LidarConfig(horizontal_res_deg=0.5))
    free = lidar.sweep(make_scene(ROAD, (0, 0, 0)))
    blocked = lidar.sweep(make_scene(ROAD, (0, 0, 0), make_actors([box(1, 12.0, 0.0, width=3.0, height=3.0)])))
    shadow = lambda p: p[(p[:, 0] > 15) & (np.abs(p[:, 1]) < 0.5) & (p[:, 2] < 0.05)]
    assert len(shadow(free)) > 10 and len(shadow(blocked)) == 0


def test_lidar_budget_padding_and_deterministic_subsampling():
    scene = busy_highway_scene()
    small = Lidar(LidarConfig(max_points=1000))
    pts, n = small.read(scene)
    assert pts.shape == (1000, 5) and n == 1000 and len(small.sweep(scene)) > 1000
    again, _ = small.read(scene)
    assert np.array_equal(pts, again)
    assert len(np.unique(pts[:, 4])) > 30  # spread over the rings, not the first rows only
    big = Lidar(LidarConfig(max_points=50_000))
    pts, n = big.read(scene)
    assert pts.shape == (50_000, 5) and 0 < n < 50_000 and not pts[n:].any()


def test_default_lidar_fits_the_schema_budget_on_a_busy_highway():
    n_returns = len(Lidar().sweep(busy_highway_scene()))
    assert 5000 < n_returns <= FrameSchemaConfig().lidar_max_points


def test_stack_sweeps_aligns_a_static_box_across_ego_motion():
    lidar = Lidar(LidarConfig(horizontal_res_deg=0.5))
    actors = make_actors([box(1, 30.0, 2.0)])
    prev_pose, cur_pose = (0.0, 0.0, 0.0), (1.5, 0.2, 0.05)
    prev = lidar.sweep(make_scene(ROAD, prev_pose, actors))
    cur = lidar.sweep(make_scene(ROAD, cur_pose, actors))
    both = stack_sweeps(cur, prev, ego_motion(prev_pose, cur_pose), dt_s=0.1)
    assert both.shape == (len(cur) + len(prev), 6)
    assert set(np.unique(both[:, 5]).tolist()) == {0.0, np.float32(-0.1)}
    # the box's rear face (world x = 28) seen now, from both sweeps, lies on the same line in the ego frame
    c, s = math.cos(0.05), math.sin(0.05)
    for t in (0.0, np.float32(-0.1)):
        sel = both[(both[:, 5] == t) & (both[:, 2] > 0.05)]
        wx = cur_pose[0] + c * sel[:, 0] - s * sel[:, 1]
        assert len(sel) > 5 and np.allclose(wx[np.abs(wx - 28.0) < 0.5], 28.0, atol=1e-3)
    with pytest.raises(DrivekitError, match="4x4"):
        stack_sweeps(cur, prev, np.eye(3))
    with pytest.raises(DrivekitError, match="same C"):
        stack_sweeps(cur, prev[:, :4], np.eye(4))


def test_imu_gnss_speed_and_measurements():
    scene = make_scene(ROAD, (12.0, -3.0, 0.4), speed=13.0, yaw_rate=0.2, ax=1.5, ay=-0.5)
    exact = EgoSensors(EgoSensorNoise(0, 0, 0, 0, 0))
    accel, gyro = exact.imu(scene)
    assert np.allclose(accel, [1.5, -0.5, 9.81]) and np.allclose(gyro, [0, 0, 0.2])
    assert np.allclose(exact.gnss(scene), [12.0, -3.0, 0.0]) and exact.speed(scene) == np.float32(13.0)
    noisy = EgoSensors(EgoSensorNoise(gnss_std=0.5, gnss_vertical_std=1.0), seed=5)
    fixes = np.array([noisy.gnss(scene) for _ in range(2000)])
    assert abs(fixes[:, 0].std() - 0.5) < 0.05 and abs(fixes[:, 2].std() - 1.0) < 0.1
    assert abs(fixes[:, 0].mean() - 12.0) < 0.05
    assert np.array_equal(EgoSensors(seed=9).gnss(scene), EgoSensors(seed=9).gnss(scene))
    m = measurements((0.3, -0.2, 0.0), scene)
    assert m.dtype == np.float32 and np.allclose(m, [0.3, -0.2, 0.0, gear(13.0) / 5, 13.0, 0.0])
    assert [gear(v) for v in (-1.0, 0.0, 7.0, 12.0, 17.0, 30.0)] == [0, 1, 2, 3, 4, 5]
    with pytest.raises(DrivekitError, match="triple"):
        measurements((0.3, 0.1), scene)
    with pytest.raises(DrivekitError, match="noise"):
        EgoSensors(EgoSensorNoise(gnss_std=-1))


SENSOR_FIELDS = ("camera.", "lidar.", "imu.", "gnss.position", "speed", "measurements")


@pytest.mark.parametrize("extras", [False, True])
def test_sensor_suite_matches_the_schema_field_by_field(extras):
    cfg = FrameSchemaConfig(cameras=default_cameras(distortion=extras), camera_depth=extras, camera_semantic=extras,
                            lidar_max_points=4096)
    schema = FrameSchema(cfg)
    suite = SensorSuite(cfg, seed=1)
    out = suite.read(busy_highway_scene(), (0.2, 0.0, 0.0))
    assert set(out) == {n for n in schema.names if n.startswith(SENSOR_FIELDS)}
    for name, value in out.items():
        schema.validate({name: value}, partial=True)
        assert np.asarray(value).dtype == schema[name].np_dtype, name
    assert out["lidar.points"].shape == (4096, 5)
    with pytest.raises(FrameValueError, match="lidar.points"):
        schema.validate({"lidar.points": out["lidar.points"][:100]}, partial=True)


def test_sensor_suite_is_reproducible_by_seed():
    scene = busy_highway_scene()
    a = SensorSuite(seed=3).read(scene, (0, 0, 0))
    b = SensorSuite(seed=3).read(scene, (0, 0, 0))
    c = SensorSuite(seed=4).read(scene, (0, 0, 0))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["camera.front.image"], c["camera.front.image"])
    assert not np.array_equal(a["gnss.position"], c["gnss.position"])
    suite = SensorSuite(seed=3)
    suite.read(scene, (0, 0, 0))
    suite.reset(3)
    assert np.array_equal(suite.read(scene, (0, 0, 0))["gnss.position"], a["gnss.position"])
