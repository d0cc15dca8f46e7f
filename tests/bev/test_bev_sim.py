"""The BEV rasteriser on real highway-env episodes (datatools.sim)."""
import numpy as np
import pytest

from schemas import get_layout
from datatools.bev.rasterize import BevHistory, BevRasterizer, world_to_pixel
from datatools.bev.segmentation import from_segmentation, to_segmentation
from datatools.sim.scenarios import make_scenario

LAYOUT = get_layout("roach15")
VEH = [LAYOUT.channel_index(f"vehicle.t{h}") for h in LAYOUT.history_steps]


def pixel_of(world_xy, scene):
    u, v = world_to_pixel(np.asarray(world_xy, np.float64), scene.ego.pose, LAYOUT)
    return int(np.floor(v)), int(np.floor(u))


def in_view(rc, margin=3):
    return margin <= rc[0] < 192 - margin and margin <= rc[1] < 192 - margin


@pytest.mark.parametrize("scenario,steps", [("highway", 24), ("intersection-left", 12)])
def test_real_episode_rasters(scenario, steps):
    sim = make_scenario(scenario, seed=3)
    scene = sim.reset(3)
    rast, hist = BevRasterizer(), BevHistory()
    past_positions = []
    for k in range(steps):
        if k:
            scene = sim.step([0.1, 0.0])
        masks = rast.rasterize(scene, hist)
        past_positions.append({int(i): (x, y) for i, x, y in zip(scene.actors_world.ids, scene.actors_world.x,
                                                                 scene.actors_world.y)})
        if scene.done:
            break
    assert masks.shape == LAYOUT.shape and masks.dtype == np.uint8
    # the ego stands on the road, on its route
    assert masks[0, 151, 95] == 255 and masks[1, 150, 95] == 255
    assert set(np.unique(masks[2])) <= {0, 120, 255} and (masks[2] > 0).any()
    # every other vehicle whose centre is in view is drawn there now; 15 steps back at t-16
    now, oldest = past_positions[-1], past_positions[max(len(past_positions) - 16, 0)]
    seen = 0
    for aid, xy in now.items():
        rc = pixel_of(xy, scene)
        if in_view(rc):
            assert masks[VEH[-1]][rc] == 255, (aid, rc)
            seen += 1
        if aid in oldest and in_view(pixel_of(oldest[aid], scene)):
            assert masks[VEH[0]][pixel_of(oldest[aid], scene)] == 255
    if scenario == "highway":
        assert seen >= 1  # dense traffic: someone is near
    for k, ch in enumerate(LAYOUT.channels):
        if not ch.produced:
            assert not masks[k].any()
    # segmentation round trip on real data
    assert np.array_equal(from_segmentation(to_segmentation(masks, LAYOUT), masks[1], LAYOUT), masks)
    sim.close()
