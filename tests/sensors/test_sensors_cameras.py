import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from schemas import PAPER_DISTORTION, CameraConfig, FrameSchema, FrameSchemaConfig
from schemas.errors import DrivekitError
from datatools.bev.synthetic_scene import crossing, make_actors, make_scene, straight_road
from datatools.sensors.cameras import (Camera, CameraRig, SEMANTIC_VEHICLE, default_cameras, undistort_points,
                                       render_cameras, undistort)

FRONT = default_cameras()[0]


def rvec_tvec(cam: Camera):
    rvec, _ = cv2.Rodrigues(cam.ego_to_cam[:3, :3])
    return rvec, cam.ego_to_cam[:3, 3]


def test_extrinsics_point_each_camera_where_the_paper_mounts_it():
    cams = {c.name: Camera(c) for c in default_cameras()}
    targets = {"front": (20.0, 0.0), "left": (0.0, 20.0), "right": (0.0, -20.0), "back": (-20.0, 0.0)}
    for name, (x, y) in targets.items():
        cam = cams[name]
        u, v = cam.project(np.array([[x + cam.cfg.x, y + cam.cfg.y, cam.cfg.z]]))[0]
        assert abs(u - cam.K[0, 2]) < 1e-6 and abs(v - cam.K[1, 2]) < 1e-6, name
    front = cams["front"]
    ahead_left_up = front.project(np.array([[20.0, 3.0, 4.0]]))[0]
    assert ahead_left_up[0] < front.K[0, 2] and ahead_left_up[1] < front.K[1, 2]  # left = left, up = up
    r = front.extrinsics[:3, :3]
    assert np.allclose(r @ [0, 0, 1], [1, 0, 0]) and np.allclose(r @ [1, 0, 0], [0, -1, 0])
    assert np.allclose(r @ [0, 1, 0], [0, 0, -1]) and np.allclose(front.extrinsics[:3, 3], [1.5, 0, 2.5])
    down = Camera(replace(FRONT, pitch_deg=10.0))
    assert down.project(np.array([[21.5, 0.0, 2.5]]))[0][1] < down.K[1, 2]  # tilted down: the horizon rises


def test_pinhole_projection_matches_opencv_for_a_general_pose():
    cfg = CameraConfig("odd", width=200, height=120, fov_deg=70, x=0.7, y=-0.4, z=1.9, yaw_deg=23.0, pitch_deg=6.0,
                       distortion=PAPER_DISTORTION)
    cam = Camera(cfg)
    pts = np.array([[15.0, 3.0, 1.0], [8.0, -1.0, 0.0], [30.0, 12.0, 3.0]])
    rvec, tvec = rvec_tvec(cam)
    ref, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, cam.K, cam.D)
    assert np.allclose(cam.project(pts), ref.reshape(-1, 2))
    # by hand, without distortion: K (R^T (p - t))
    cam_pts = (pts - cam.extrinsics[:3, 3]) @ cam.extrinsics[:3, :3]
    by_hand = (cam_pts @ cam.K.T)[:, :2] / cam_pts[:, 2:3]
    ref0, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, cam.K, np.zeros(5))
    assert np.allclose(by_hand, ref0.reshape(-1, 2))


@pytest.mark.parametrize("distortion", [(0.0,) * 5, PAPER_DISTORTION, (-0.25, 0.05, 0.001, -0.002, 0.0)])
def test_rendered_box_lands_where_opencv_projects_it(distortion):
    cfg = replace(FRONT, width=320, height=192, distortion=distortion)
    box = (7, 0, 25.0, 4.0, 0.3, 0.6, 0.6, 3.0, 0.0, 0.0)  # a 0.6 m post, 3 m tall, ahead-left
    scene = make_scene(straight_road(), (0.0, 0.0, 0.0), make_actors([box]))
    out = CameraRig((cfg,), semantic=True, noise_std=0.0).render(scene)
    mask = out["camera.front.semantic"] == SEMANTIC_VEHICLE
    rows, cols = np.nonzero(mask)
    cam = Camera(cfg)
    sx, sy = np.array([1, 1, -1, -1]) * 0.3, np.array([1, -1, -1, 1]) * 0.3
    corners = np.array([[25.0 + a * math.cos(0.3) - b * math.sin(0.3), 4.0 + a * math.sin(0.3) + b * math.cos(0.3), z]
                        for a, b in zip(sx, sy) for z in (0.0, 3.0)])
    rvec, tvec = rvec_tvec(cam)
    uv, _ = cv2.projectPoints(corners.reshape(-1, 1, 3), rvec, tvec, cam.K, cam.D)
    uv = uv.reshape(-1, 2)
    assert abs(cols.min() - uv[:, 0].min()) <= 1.0 and abs(cols.max() - uv[:, 0].max()) <= 1.0
    assert abs(rows.min() - uv[:, 1].min()) <= 1.0 and abs(rows.max() - uv[:, 1].max()) <= 1.0


def test_ground_road_markings_sky_and_depth():
    rig = CameraRig((FRONT,), depth=True, semantic=True, noise_std=0.0)
    scene = make_scene(straight_road(lanes=3), (0.0, -4.0, 0.0))  # middle of the middle lane
    out = rig.render(scene)
    sem, depth = out["camera.front.semantic"], out["camera.front.depth"].astype(np.float32)
    cam = rig.cameras[0]

    def at(x, y, z=0.0):
        u, v = cam.project(np.array([[x, y, z]]))[0]
        return int(round(v)), int(round(u))

    assert sem[at(10.0, 0.0)] == 2  # road ahead
    assert sem[at(10.0, 9.0)] == 1  # grass beyond the left edge (road spans y in [-6, 6] around the ego)
    assert sem[at(10.0, 2.0)] == 3  # the broken line between the middle and left lanes
    assert sem[0, 80] == 0 and depth[0, 80] == 1000.0  # sky
    assert abs(depth[at(10.0, 0.0)] - (10.0 - FRONT.x)) < 0.6
    img = out["camera.front.image"]
    assert img[at(10.0, 0.0)].mean() < img[0, 80].mean()  # asphalt darker than sky


def test_box_depth_is_its_face_distance_and_boxes_occlude_far_to_near():
    rig = CameraRig((FRONT,), depth=True, semantic=True, noise_std=0.0)
    near = (1, 0, 12.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0)
    far = (2, 0, 22.0, 0.0, 0.0, 4.0, 4.0, 3.0, 0.0, 0.0)  # taller, behind the near one
    out = rig.render(make_scene(straight_road(), (0, 0, 0), make_actors([far, near])))
    cam, depth = rig.cameras[0], out["camera.front.depth"].astype(np.float32)
    u, v = cam.project(np.array([[10.0, 0.0, 0.75]]))[0]
    assert abs(depth[int(round(v)), int(round(u))] - (10.0 - FRONT.x)) < 0.1  # rear face of the near box
    u, v = cam.project(np.array([[20.0, 0.0, 2.6]]))[0]
    assert abs(depth[int(round(v)), int(round(u))] - (20.0 - FRONT.x)) < 0.1  # the far box above the near one
    assert out["camera.front.semantic"][int(round(v)), int(round(u))] == SEMANTIC_VEHICLE
    u, v = cam.project(np.array([[20.0, 0.0, 0.75]]))[0]  # the far box's low middle hides behind the near one
    assert 10.0 - FRONT.x - 0.1 < depth[int(round(v)), int(round(u))] < 14.0 - FRONT.x + 0.1
    # reversing the actor order changes nothing: faces are sorted by distance, not by list order
    again = rig.render(make_scene(straight_road(), (0, 0, 0), make_actors([near, far])))
    assert np.array_equal(again["camera.front.depth"], out["camera.front.depth"])


def test_box_behind_the_camera_is_not_drawn_and_a_box_across_the_near_plane_is():
    rig = CameraRig((FRONT,), semantic=True, noise_std=0.0)
    behind = rig.render(make_scene(straight_road(), (0, 0, 0), make_actors([(1, 0, -10.0, 0.0, 0, 4, 2, 1.5, 0, 0)])))
    assert not (behind["camera.front.semantic"] == SEMANTIC_VEHICLE).any()
    across = rig.render(make_scene(straight_road(), (0, 0, 0), make_actors([(1, 0, 3.0, 3.0, 0, 6, 2, 1.5, 0, 0)])))
    assert (across["camera.front.semantic"] == SEMANTIC_VEHICLE).mean() > 0.05


def smooth_image(h=192, w=320):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = 127 + 60 * np.sin(xx / 23.0) * np.cos(yy / 17.0) + 40 * (xx / w)
    g = 127 + 60 * np.cos(xx / 31.0 + yy / 29.0)
    b = 100 + 0.5 * yy
    return np.clip(np.stack([r, g, b], -1), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("distortion", [PAPER_DISTORTION, (-0.25, 0.05, 0.001, -0.002, 0.0)])
def test_distort_undistort_round_trip(distortion):
    cam = Camera(replace(FRONT, width=320, height=192, distortion=distortion))
    ideal = smooth_image()
    distorted = cam.distort(ideal)
    assert np.abs(distorted.astype(int) - ideal).max() > 2  # the lens does something
    back = undistort(distorted, cam.K, cam.D)
    inner = (slice(20, -20), slice(30, -30))
    err = np.abs(back[inner].astype(int) - ideal[inner]).mean()
    assert err < 1.0, err
    # points: OpenCV's distortion model forward, then undistortPoints back
    pts = np.array([[[10.0, 20.0]], [[300.0, 170.0]], [[160.0, 96.0]]])
    norm = cv2.undistortPoints(pts, cam.K, None)  # ideal pixels -> normalised rays
    rays = np.concatenate([norm.reshape(-1, 2), np.ones((3, 1))], 1)
    dist_px, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    again = undistort_points(dist_px, cam.K, cam.D)
    assert np.allclose(again, pts, atol=1e-2)


def test_noise_is_seeded_and_has_the_configured_spread():
    scene = make_scene(straight_road(), (0, 0, 0))
    clean = CameraRig((FRONT,), noise_std=0.0).render(scene)["camera.front.image"].astype(int)
    a = CameraRig((FRONT,), noise_std=4.0, seed=3).render(scene)["camera.front.image"].astype(int)
    b = CameraRig((FRONT,), noise_std=4.0, seed=3).render(scene)["camera.front.image"].astype(int)
    c = CameraRig((FRONT,), noise_std=4.0, seed=4).render(scene)["camera.front.image"].astype(int)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    d = (a - clean)[(clean > 20) & (clean < 235)]
    assert abs(d.mean()) < 0.2 and 3.4 < d.std() < 4.6


def test_camera_fields_are_exactly_the_schema_ones_and_validate():
    cfg = FrameSchemaConfig(cameras=default_cameras(distortion=True), camera_depth=True, camera_semantic=True)
    schema = FrameSchema(cfg)
    scene = make_scene(straight_road(), (0, 0, 0), make_actors([(1, 0, 12.0, 0.0, 0, 4.5, 1.8, 1.5, 0, 0)]))
    out = render_cameras(scene, CameraRig.from_schema_config(cfg))
    assert set(out) == {n for n in schema.names if n.startswith("camera.")}
    for name, value in out.items():
        schema.validate({name: value}, partial=True)
        assert value.dtype == schema[name].np_dtype, name
    assert np.allclose(out["camera.front.distortion"], PAPER_DISTORTION)


def test_bad_camera_configs_are_clear_errors():
    with pytest.raises(DrivekitError, match="fov"):
        Camera(replace(FRONT, fov_deg=180.0))
    with pytest.raises(DrivekitError, match="unique"):
        CameraRig((FRONT, FRONT))
    with pytest.raises(DrivekitError, match="noise"):
        CameraRig((FRONT,), noise_std=-1)


def test_a_map_too_large_for_a_full_raster_still_renders_its_road():
    rig = CameraRig((FRONT,), semantic=True, noise_std=0.0)
    big = crossing(length=1000.0, name="big-crossing-camera")
    out = rig.render(make_scene(big, (-10.0, 0.0, 0.0)))
    cam = rig.cameras[0]
    for (x, y), cls in (((7.0, 0.0), 2), ((7.0, 3.0), 1), ((10.0, 0.0), 2)):  # world x = -3: before the junction
        u, v = cam.project(np.array([[x, y, 0.0]]))[0]
        assert out["camera.front.semantic"][int(round(v)), int(round(u))] == cls
