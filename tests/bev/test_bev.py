import math

import cv2
import numpy as np
import pytest

from schemas import get_layout
from schemas.errors import DrivekitError
from datatools.bev.rasterize import (BevHistory, BevRasterizer, ego_to_pixel, pixel_to_ego, world_to_pixel,
                                     world_to_pixel_affine)
from datatools.bev.static_map import static_map_for, to_cv_points, apply_affine, SUBPIXEL_BITS
from datatools.bev.synthetic_scene import crossing, make_actors, make_scene, straight_road

LAYOUT = get_layout("roach15")
VEH = [LAYOUT.channel_index(f"vehicle.t{h}") for h in LAYOUT.history_steps]


def car(aid, x, y, yaw=0.0, length=4.5, width=1.8, kind=0):
    return (aid, kind, x, y, yaw, length, width, 1.5, 0.0, 0.0)


def filled_extent(mask):
    rows, cols = np.nonzero(mask)
    return rows.min(), rows.max(), cols.min(), cols.max()


@pytest.mark.parametrize("static", ["raster", "polygons"])
def test_box_ten_metres_ahead_lands_on_its_pixels(static):
    scene = make_scene(straight_road(), (0.0, 0.0, 0.0), make_actors([car(1, 10.0, 0.0)]))
    m = BevRasterizer(static=static).rasterize(scene, BevHistory())
    now = m[LAYOUT.channel_index("vehicle.t-1")] > 0
    # rows 152 - 5 * (10 +- 2.25) = 90.75 .. 113.25, cols 96 -+ 5 * 0.9 = 91.5 .. 100.5
    r0, r1, c0, c1 = filled_extent(now)
    assert (r0, r1) in {(90, 113), (91, 113), (90, 112), (91, 112)}
    assert (c0, c1) in {(91, 100), (92, 100), (91, 99), (92, 99)}
    assert now[92:112, 92:100].all()
    rows, cols = np.nonzero(now)
    assert abs(rows.mean() + 0.5 - 102.0) < 0.6 and abs(cols.mean() + 0.5 - 96.0) < 0.6


def test_box_position_is_relative_to_a_rotated_ego():
    ego = (5.0, 3.0, math.pi / 2)  # facing world +y: 10 m ahead is world (5, 13), the box lies along y
    scene = make_scene(straight_road(), ego, make_actors([car(1, 5.0, 13.0, yaw=math.pi / 2)]))
    now = BevRasterizer().rasterize(scene)[VEH[-1]] > 0
    rows, cols = np.nonzero(now)
    assert abs(rows.mean() + 0.5 - 102.0) < 0.6 and abs(cols.mean() + 0.5 - 96.0) < 0.6
    assert rows.max() - rows.min() > 2 * (cols.max() - cols.min())  # long axis still points up the image


def test_small_box_is_clamped_to_the_minimum_half_extent():
    scene = make_scene(straight_road(), (0, 0, 0), make_actors([car(1, 10.0, 5.0, length=1.0, width=0.5)]))
    now = BevRasterizer().rasterize(scene)[VEH[-1]] > 0
    r0, r1, c0, c1 = filled_extent(now)
    assert 7 <= r1 - r0 + 1 <= 9 and 7 <= c1 - c0 + 1 <= 9  # 2 x 0.8 m = 8 px both ways


def test_ego_is_not_drawn_and_other_vehicles_are():
    scene = make_scene(straight_road(), (0, 0, 0), make_actors([car(1, -6.0, -4.0)]))
    m = BevRasterizer().rasterize(scene)
    ego_rows = slice(152 - 13, 152 + 13)
    ego_cols = slice(96 - 5, 96 + 5)
    for ch in VEH:
        assert not m[ch, ego_rows, ego_cols].any()
        assert m[ch].any()  # the car behind-right is there (30 px below ego, 20 px right)


def test_history_clamps_while_short_and_uses_current_ego_frame():
    rast, hist = BevRasterizer(), BevHistory()
    road = straight_road(length=2000)

    def scene_at(n):
        # the ego drives 0.5 m per step, the car 1.0 m per step
        return make_scene(road, (0.5 * n, 0.0, 0.0), make_actors([car(1, 10.0 + n, 0.0)]), step=n)

    def centre_row(mask):
        return np.nonzero(mask)[0].mean() + 0.5

    def expected_row(past, now):
        return 152 - 5 * (10.0 + past - 0.5 * now)

    for n in range(3):
        m = rast.rasterize(scene_at(n), hist)
    assert len(hist) == 3
    # queue of 3: -16, -11 and -6 all clamp to the oldest entry (step 0), -1 is step 2
    for ch, past in zip(VEH, (0, 0, 0, 2)):
        assert abs(centre_row(m[ch]) - expected_row(past, 2)) < 0.6
    for n in range(3, 25):
        m = rast.rasterize(scene_at(n), hist)
    assert len(hist) == LAYOUT.queue_len
    for ch, h in zip(VEH, LAYOUT.history_steps):
        assert abs(centre_row(m[ch]) - expected_row(24 + h + 1, 24)) < 0.6
    # rasterising the same step twice does not shift the history
    again = rast.rasterize(scene_at(24), hist)
    assert np.array_equal(again, m)
    # an earlier step is a new episode: the queue restarts
    rast.rasterize(scene_at(0), hist)
    assert len(hist) == 1


def test_history_refuses_ego_frame_actors_and_empty_queue():
    scene = make_scene(straight_road(), (0, 0, 0), make_actors([car(1, 10, 0)], frame="ego"))
    with pytest.raises(DrivekitError, match="actors_world"):
        BevHistory().push(scene)
    with pytest.raises(DrivekitError, match="empty"):
        BevHistory().at(-1)


@pytest.mark.parametrize("static", ["raster", "polygons"])
def test_junction_overlap_has_no_hole(static):
    scene = make_scene(crossing(), (-10.0, 0.0, 0.0))
    road = BevRasterizer(static=static).rasterize(scene)[0] > 0
    px = world_to_pixel(np.array([[x, y] for x in np.arange(-1.8, 1.9, 0.3) for y in np.arange(-1.8, 1.9, 0.3)]),
                        scene.ego.pose, LAYOUT).astype(int)
    assert road[px[:, 1], px[:, 0]].all()
    # the naive single multi-contour fill of the same lanes leaves the overlap empty (even-odd rule)
    sm = static_map_for(scene.map)
    naive = np.zeros((192, 192), np.uint8)
    a2 = world_to_pixel_affine(*scene.ego.pose, LAYOUT)
    cv2.fillPoly(naive, [to_cv_points(apply_affine(a2, p)) for p in sm.chunks.road], 255, shift=SUBPIXEL_BITS)
    assert not naive[px[:, 1], px[:, 0]].all()


def test_lane_markings_solid_and_broken_and_route_width():
    scene = make_scene(straight_road(lanes=3), (0.0, 0.0, 0.0))
    m = BevRasterizer().rasterize(scene)
    lane, route, road = m[2], m[1], m[0]
    row = 100
    for y, value in ((2.0, 255), (-2.0, 120), (-6.0, 120), (-10.0, 255)):
        u = int(96 - 5 * y)
        assert value in lane[row, u - 2:u + 2], (y, lane[row, u - 3:u + 3])
    assert set(np.unique(lane)) == {0, 120, 255}
    # road covers y in [-10, 2]: cols 86 .. 146
    assert road[row, 87:146].all() and not road[row, :84].any() and not road[row, 148:].any()
    width = np.count_nonzero(route[row])
    assert 15 <= width <= 17 and route[row, 96]
    assert not route[170:].any()  # the remaining route starts at the ego, nothing behind it
    for k, ch in enumerate(LAYOUT.channels):
        if not ch.produced:
            assert not m[k].any()


def test_pedestrians_stay_out_of_channels_the_layout_does_not_produce():
    scene = make_scene(straight_road(), (0, 0, 0), make_actors([car(1, 8.0, 0.0, length=0.5, width=0.5, kind=1)]))
    m = BevRasterizer().rasterize(scene)
    assert not m[7:].any() and not m[VEH].any()


def test_raster_and_polygon_modes_agree():
    rows = [car(i, 3.0 * i - 20, -4.0 * (i % 3), yaw=0.1 * i) for i in range(15)]
    scene = make_scene(straight_road(lanes=3), (2.0, -3.0, 0.3), make_actors(rows))
    a = BevRasterizer(static="raster").rasterize(scene)
    b = BevRasterizer(static="polygons").rasterize(scene)
    assert (a[0] == b[0]).mean() > 0.99
    assert (a[2] > 0).sum() > 0 and abs(int((a[2] > 0).sum()) - int((b[2] > 0).sum())) < 0.2 * (b[2] > 0).sum()
    assert np.array_equal(a[1:2], b[1:2]) and np.array_equal(a[3:], b[3:])


def test_pixel_helpers_round_trip_and_extent():
    pts = np.array([[0.0, 0.0], [30.4, 0.0], [-8.0, 19.2], [12.3, -4.5]])
    uv = ego_to_pixel(pts, LAYOUT)
    assert np.allclose(uv[0], [96, 152]) and np.allclose(uv[1], [96, 0]) and np.allclose(uv[2], [0, 192])
    assert np.allclose(pixel_to_ego(uv, LAYOUT), pts)
    pose = (100.0, -20.0, 2.0)
    world = pts @ np.array([[math.cos(2.0), math.sin(2.0)], [-math.sin(2.0), math.cos(2.0)]]) + [100.0, -20.0]
    assert np.allclose(world_to_pixel(world, pose, LAYOUT), uv)
    assert np.allclose(apply_affine(world_to_pixel_affine(*pose, LAYOUT), world), uv)


def test_unknown_static_mode_is_a_clear_error():
    with pytest.raises(DrivekitError, match="static BEV mode"):
        BevRasterizer(static="tiles")


def test_a_map_too_large_for_a_raster_falls_back_to_polygons():
    big = crossing(length=1000.0, name="big-crossing")  # 1 km x 1 km: 25 Mpx at 5 px/m
    sm = static_map_for(big)
    assert not sm.fits_raster(5.0) and sm.raster_ppm(5.0) < 5.0
    scene = make_scene(big, (-10.0, 0.0, 0.0))
    road = BevRasterizer().rasterize(scene)[0]
    assert road[152, 96] == 255 and road[40, 96] == 255 and road[152, 10] == 0
    with pytest.raises(DrivekitError, match="too large"):
        BevRasterizer(static="raster").rasterize(scene)
