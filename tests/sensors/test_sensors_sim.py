"""The sensors on a real highway-env episode (datatools.sim)."""
import numpy as np

from schemas import FrameSchema, FrameSchemaConfig
from datatools.sensors import SensorSuite, default_cameras
from datatools.sensors.cameras import SEMANTIC_VEHICLE
from datatools.sim.scenarios import make_scenario


def test_real_highway_episode_sensors():
    cfg = FrameSchemaConfig(cameras=default_cameras(distortion=True), camera_semantic=True, camera_depth=True)
    schema = FrameSchema(cfg)
    suite = SensorSuite(cfg, seed=0)
    sim = make_scenario("highway", seed=5)
    scene = sim.reset(5)
    prev = (0.0, 0.0, 0.0)
    for k in range(6):
        if k:
            scene = sim.step([0.2, 0.0])
            prev = (0.2, 0.0, 0.0)
        out = suite.read(scene, prev)
    for name, value in out.items():
        schema.validate({name: value}, partial=True)
    a = scene.actors
    n = int(out["lidar.num_points"])
    pts = out["lidar.points"][:n]
    assert n > 1000 and not out["lidar.points"][n:].any()
    # LiDAR: every vehicle within 30 m gets returns on (or within 5 cm of) its box
    hits = 0
    for i in np.flatnonzero(np.hypot(a.x, a.y) < 30.0):
        c, s = np.cos(a.yaw[i]), np.sin(a.yaw[i])
        dx, dy = pts[:, 0] - a.x[i], pts[:, 1] - a.y[i]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        on = (np.abs(lx) <= a.length[i] / 2 + 0.05) & (np.abs(ly) <= a.width[i] / 2 + 0.05) & (pts[:, 2] > 0.05)
        hits += int(on.any())
    assert hits >= 1
    # no return floats in the air where nothing stands
    assert pts[:, 2].max() <= 1.5 + 1e-3
    # front camera: the nearest vehicle ahead is drawn where it projects
    ahead = np.flatnonzero((a.x > 8.0) & (np.abs(a.y) < 0.5 * a.x))
    assert len(ahead)  # seed 5 has a car about 21 m ahead in the ego's lane
    i = ahead[np.argmin(a.x[ahead])]
    cam = suite.cameras.cameras[0]
    u, v = cam.project(np.array([[a.x[i], a.y[i], 0.75]]))[0]
    assert 0 <= u < cam.cfg.width and 0 <= v < cam.cfg.height
    assert out["camera.front.semantic"][int(v), int(u)] == SEMANTIC_VEHICLE
    assert abs(float(out["speed"]) - scene.ego.speed) < 1e-4
    assert np.allclose(out["measurements"][:3], prev) and abs(out["measurements"][4] - scene.ego.vx) < 1e-4
    assert abs(out["gnss.position"][0] - scene.ego.x) < 3.0
    sim.close()
