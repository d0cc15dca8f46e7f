"""The TCP/DriveAdapter safety rule on hand-built scenes and on a real highway-env episode."""
import numpy as np
import pytest

from datatools.sim.safety_rule import (RULE_IMMINENT, RULE_NONE, RULE_PEDESTRIAN, RULE_VEHICLE, SafetyRule,
                                       SafetyRuleParams, only_ap_brake)
from datatools.sim.state import Actors, EgoState, MapGeometry, SceneState, actors_to_ego
from schemas import RULE_IDS


def scene_with(actors: list[tuple], speed: float = 5.0, ego_pose=(0.0, 0.0, 0.0)) -> SceneState:
    """actors: (x, y, yaw, speed, kind) in the world frame; the ego drives along its yaw."""
    ex, ey, eyaw = ego_pose
    ego = EgoState(x=ex, y=ey, yaw=eyaw, speed=speed, vx=speed, vy=0.0, ax=0.0, ay=0.0, yaw_rate=0.0)
    n = len(actors)
    a = np.array(actors, dtype=np.float64).reshape(n, 5)
    walker = a[:, 4] == 1
    world = Actors(np.arange(1, n + 1, dtype=np.int64), a[:, 4].astype(np.int8), a[:, 0], a[:, 1], a[:, 2],
                   np.where(walker, 0.5, 5.0), np.where(walker, 0.5, 2.0), np.full(n, 1.5), a[:, 3] * np.cos(a[:, 2]),
                   a[:, 3] * np.sin(a[:, 2]), "world")
    return SceneState(step=0, t_ns=0, ego=ego, actors=actors_to_ego(world, ex, ey, eyaw), actors_world=world,
                      map=MapGeometry([]), route_world=np.zeros((2, 2)), route=np.zeros((2, 2)), route_length_m=0.0,
                      route_progress_m=0.0, command=0, target_point=np.zeros(2))


rule = SafetyRule()


def test_fires_for_a_car_ahead_in_the_cone_not_behind():
    final, fired, rid = rule.apply(scene_with([(9.0, 0.5, 0.0, 3.0, 0)]), [0.6, 0.4])
    assert fired and rid == RULE_VEHICLE and RULE_IDS[rid] == "vehicle_ahead"
    assert final[0] == -1.0 and final[1] == pytest.approx(0.2)  # throttle 0, brake 1, steer x 0.5
    final, fired, rid = rule.apply(scene_with([(-9.0, 0.5, 0.0, 3.0, 0)]), [0.6, 0.4])
    assert not fired and rid == RULE_NONE and np.allclose(final, [0.6, 0.4])


def test_cone_lookahead_grows_with_speed():
    far = [(25.0, 0.0, 0.0, 0.0, 0)]
    assert rule.check(scene_with(far, speed=3.0))[0] == RULE_NONE  # look-ahead max(10, 9) = 10 m
    assert rule.check(scene_with(far, speed=9.0))[0] == RULE_VEHICLE  # 27 m
    # outside the 30 deg cone
    assert rule.check(scene_with([(8.0, 6.0, 0.0, 0.0, 0)], speed=9.0))[0] == RULE_NONE
    # the rule works in the ego frame: same geometry with the ego rotated and moved
    yaw = 2.0
    pos = np.array([3.0, -4.0]) + 9.0 * np.array([np.cos(yaw), np.sin(yaw)])
    assert rule.check(scene_with([(pos[0], pos[1], yaw, 0.0, 0)], ego_pose=(3.0, -4.0, yaw)))[0] == RULE_VEHICLE


def test_heading_difference_filter_for_vehicles():
    # a car crossing our path at 90 deg, 17 deg off our heading line: filtered out
    crossing = (8.0, 8.0 * np.tan(np.radians(17)), np.pi / 2, 5.0, 0)
    assert rule.check(scene_with([crossing]))[0] == RULE_NONE
    # the same car nearly dead ahead (within 15 deg) fires whatever its heading, if it moves
    assert rule.check(scene_with([(8.0, 1.0, np.pi / 2, 5.0, 0)]))[0] == RULE_VEHICLE
    assert rule.check(scene_with([(8.0, 1.0, np.pi, 0.0, 0)]))[0] == RULE_NONE  # stopped, facing us
    tcp = SafetyRule(SafetyRuleParams(lateral_limit_m=None, dead_ahead_min_speed=0.0, imminent_horizon_s=None))
    assert tcp.check(scene_with([(8.0, 1.0, np.pi, 0.0, 0)]))[0] == RULE_VEHICLE
    # a static obstacle is not filtered by heading
    assert rule.check(scene_with([crossing[:4] + (2,)]))[0] == RULE_VEHICLE


def test_pedestrian_line_test_and_imminent_collision():
    walker = (6.0, -3.0, np.pi / 2, 1.4, 1)  # walking towards our heading ray from the right
    assert rule.check(scene_with([walker]))[0] == RULE_PEDESTRIAN
    away = (6.0, -4.0, -np.pi / 2, 1.4, 1)  # walking away from it, its segment starts 1 m off our ray
    assert rule.check(scene_with([away]))[0] == RULE_NONE
    # a car touching our front corner from the side, outside the cone: collision imminent
    side = (3.0, 2.2, np.pi / 2, 2.0, 0)
    assert rule.check(scene_with([side]))[0] == RULE_IMMINENT
    assert SafetyRule(SafetyRuleParams(imminent_horizon_s=None)).check(scene_with([side]))[0] == RULE_NONE
    # standing still, the same car beside our bumper is no hazard (it would hold us while it waits for us)
    assert rule.check(scene_with([side], speed=0.0))[0] == RULE_NONE


def test_lateral_limit_is_the_only_deviation_from_tcp():
    next_lane = [(30.0, 4.0, 0.0, 25.0, 0)]  # a car in the next lane at highway speed
    assert rule.check(scene_with(next_lane, speed=25.0))[0] == RULE_NONE
    tcp = SafetyRule(SafetyRuleParams(lateral_limit_m=None))
    assert tcp.check(scene_with(next_lane, speed=25.0))[0] == RULE_VEHICLE


def test_only_ap_brake():
    assert only_ap_brake([0.3, 0.0], True) and only_ap_brake([0.0, 0.0], True)
    assert not only_ap_brake([-0.2, 0.0], True)  # the policy was braking already
    assert not only_ap_brake([0.3, 0.0], False)


def test_rule_on_a_real_episode():
    from datatools.sim.scenarios import make_scenario
    sim = make_scenario("highway", 4)
    s = sim.reset()
    fired_any = False
    for _ in range(40):
        final, fired, rid = rule.apply(s, [1.0, 0.0])  # full throttle into the traffic ahead
        fired_any |= fired
        assert rid in RULE_IDS and (fired == (rid != RULE_NONE))
        s = sim.step(final)
        if s.done:
            break
    assert fired_any and not s.collision


# ---------------------------------------------------------------- the look-ahead's boundaries, both sides of each
def _ahead(dist: float, angle_deg: float = 0.0, yaw: float = 0.0, kind: int = 2) -> tuple:
    a = np.radians(angle_deg)
    return (dist * np.cos(a), dist * np.sin(a), yaw, 0.0, kind)


def test_lookahead_floor_is_10_m_at_low_speed():
    # 2 m/s: 3 s x 2 m/s = 6 m, so the 10 m floor decides (the imminent strip reaches only 3.5 m)
    assert rule.check(scene_with([_ahead(9.5)], speed=2.0))[0] == RULE_VEHICLE
    assert rule.check(scene_with([_ahead(10.5)], speed=2.0))[0] == RULE_NONE
    # standing still the floor alone is the look-ahead
    assert rule.check(scene_with([_ahead(9.9)], speed=0.0))[0] == RULE_VEHICLE
    assert rule.check(scene_with([_ahead(10.1)], speed=0.0))[0] == RULE_NONE


@pytest.mark.parametrize("speed", [5.0, 8.0, 12.0])
def test_lookahead_horizon_is_3_s_of_the_ego_speed(speed):
    reach = 3.0 * speed
    for kind in (0, 2):  # a car driving our way and a static obstacle
        assert rule.check(scene_with([_ahead(reach - 0.3, kind=kind)], speed=speed))[0] == RULE_VEHICLE
        assert rule.check(scene_with([_ahead(reach + 0.3, kind=kind)], speed=speed))[0] == RULE_NONE


def test_cone_is_30_deg_either_side():
    # 4.5 m away at 29 / 31 deg: 2.2 / 2.3 m to the side, inside the 2.5 m lateral limit; standing still, so
    # the imminent strip is empty and only the cone decides
    for side in (1, -1):
        assert rule.check(scene_with([_ahead(4.5, side * 29.0)], speed=0.0))[0] == RULE_VEHICLE
        assert rule.check(scene_with([_ahead(4.5, side * 31.0)], speed=0.0))[0] == RULE_NONE
    # TCP's rule (no lateral limit, no imminent strip): the same cone at 9 m and, moving, at 3 s
    tcp = SafetyRule(SafetyRuleParams(lateral_limit_m=None, imminent_horizon_s=None))
    assert tcp.check(scene_with([_ahead(9.0, 29.0)], speed=0.0))[0] == RULE_VEHICLE
    assert tcp.check(scene_with([_ahead(9.0, 31.0)], speed=0.0))[0] == RULE_NONE
    assert tcp.check(scene_with([_ahead(23.0, -29.0)], speed=8.0))[0] == RULE_VEHICLE
    assert tcp.check(scene_with([_ahead(23.0, -31.0)], speed=8.0))[0] == RULE_NONE


def test_heading_difference_is_60_deg_outside_the_dead_ahead_band():
    # 20 deg off our heading line (outside the 15 deg dead-ahead band), 6 m away: 2.05 m to the side
    for sign in (1, -1):
        assert rule.check(scene_with([_ahead(6.0, 20.0, sign * np.radians(59), kind=0)], speed=0.0))[0] == RULE_VEHICLE
        assert rule.check(scene_with([_ahead(6.0, 20.0, sign * np.radians(61), kind=0)], speed=0.0))[0] == RULE_NONE
    # the same car at 14 deg, moving, fires whatever its heading; at 16 deg it does not
    moving = lambda ang: (6.0 * np.cos(np.radians(ang)), 6.0 * np.sin(np.radians(ang)), np.pi, 3.0, 0)
    assert rule.check(scene_with([moving(14.0)], speed=0.0))[0] == RULE_VEHICLE
    assert rule.check(scene_with([moving(16.0)], speed=0.0))[0] == RULE_NONE


def test_lateral_limit_is_2_5_m():
    assert rule.check(scene_with([(8.0, 2.4, 0.0, 0.0, 2)], speed=5.0))[0] == RULE_VEHICLE
    assert rule.check(scene_with([(8.0, 2.6, 0.0, 0.0, 2)], speed=5.0))[0] == RULE_NONE


# ---------------------------------------------------------------- gaps the mutation run (scripts/mutation.sh) found
def test_nothing_found_is_rule_none_and_actor_minus_one():
    assert rule.check(scene_with([])) == (RULE_NONE, -1)
    assert rule.check(scene_with([(-9.0, 0.5, 0.0, 3.0, 0)])) == (RULE_NONE, -1)


def test_a_nearer_actor_that_is_no_hazard_does_not_hide_a_farther_one():
    # the hazard (id 2) is a static obstacle 9 m dead ahead; in front of it, each filter in turn drops a nearer actor
    hazard = (9.0, 0.0, 0.0, 0.0, 2)
    nearer = {
        "pedestrian off our ray": (3.0, 5.0, 0.0, 1.0, 1),
        "outside the cone": (4.0, 3.0, 0.0, 0.0, 2),
        "oncoming, off the dead-ahead band": (5.0, 2.0, np.pi, 0.0, 0),
        "beyond the lateral limit": (6.0, 2.8, 0.0, 0.0, 2),
    }
    for why, actor in nearer.items():
        assert rule.check(scene_with([actor, hazard], speed=0.0)) == (RULE_VEHICLE, 2), why
        assert rule.check(scene_with([hazard, actor], speed=0.0)) == (RULE_VEHICLE, 1), why


def test_lookahead_and_lateral_limit_include_their_boundary():
    # "within" 10 m and 2.5 m: exactly on the boundary fires
    assert rule.check(scene_with([(10.0, 0.0, 0.0, 0.0, 2)], speed=0.0))[0] == RULE_VEHICLE
    assert rule.check(scene_with([(8.0, 2.5, 0.0, 0.0, 2)], speed=0.0))[0] == RULE_VEHICLE


def test_apply_returns_float32_for_any_input_shape_and_type():
    for native in ([0.6, 0.4], np.array([[0.6, 0.4]]), (1, 0)):
        for scene in (scene_with([]), scene_with([(9.0, 0.0, 0.0, 0.0, 2)], speed=0.0)):
            final, fired, _ = rule.apply(scene, native)
            assert final.dtype == np.float32 and final.shape == (2,)
    assert only_ap_brake(np.array([[0.3, -0.5]]), True) and not only_ap_brake(np.array([[-0.3, 0.5]]), True)


def test_imminent_strip_is_our_width_from_the_bumper_to_half_a_second_ahead():
    # ego 5 m x 2 m: bumper at 2.5 m; at 10 m/s the strip reaches 5 m further, to 7.5 m, 1 m either side
    fast = 10.0
    in_far_end = (8.5, 0.0, 0.0, 0.0, 2)  # box x 6..11: its rear is inside the strip's far end
    assert rule.check(scene_with([in_far_end], speed=fast))[0] == RULE_IMMINENT
    offset = (5.0, 1.8, 0.0, 0.0, 2)  # box y 0.8..2.8 overlaps the strip's 1 m half-width
    assert rule.check(scene_with([offset], speed=fast))[0] == RULE_IMMINENT
    wide = (5.0, 3.2, 0.0, 0.0, 2)  # box y 2.2..4.2: clear of the strip (and beyond the lateral limit)
    assert rule.check(scene_with([wide], speed=fast))[0] == RULE_NONE
    # a margin widens the strip
    margin = SafetyRule(SafetyRuleParams(imminent_margin_m=1.5))
    assert margin.check(scene_with([wide], speed=fast))[0] == RULE_IMMINENT
    # at 2 m/s the strip is 1 m long and still checked: a box 0.5 m ahead of our bumper is imminent
    assert rule.check(scene_with([(5.5, 0.0, 0.0, 0.0, 2)], speed=2.0))[0] == RULE_IMMINENT


def test_walker_segment_is_8_m_long_from_3_m_behind_a_moving_walker():
    # 2 m past our ray, walking away from it: the part behind the walker still crosses
    assert rule.check(scene_with([(5.0, -2.0, -np.pi / 2, 1.4, 1)], speed=0.0))[0] == RULE_PEDESTRIAN
    # slow (0.5 m/s) but moving: the full 8 m segment counts, 3 m behind to 5 m ahead, which reaches our ray
    assert rule.check(scene_with([(5.0, 5.0, -np.pi / 2, 0.5, 1)], speed=0.0))[0] == RULE_PEDESTRIAN
    # standing (0.01 m/s) 1 m beside our ray, facing it: its segment shrinks with its speed and stays clear
    assert rule.check(scene_with([(5.0, 1.0, -np.pi / 2, 0.01, 1)], speed=0.0))[0] == RULE_NONE


def _crosses(p1, d1, p2, d2) -> bool:
    """Reference: orientation test of two closed segments in general position."""
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    a, b, c, d = p1, p1 + d1, p2, p2 + d2
    return orient(a, b, c) != orient(a, b, d) and orient(c, d, a) != orient(c, d, b)


def test_segment_crossing_against_an_orientation_test_and_at_its_ends():
    from datatools.sim.safety_rule import _segments_intersect

    rng = np.random.default_rng(0)
    for scale in (5.0, 0.4):  # 0.4: segments whose cross product is far below 1 still cross
        for _ in range(300):
            p1, d1, p2, d2 = (rng.uniform(-scale, scale, 2) for _ in range(4))
            assert _segments_intersect(p1, d1, p2, d2) == _crosses(p1, d1, p2, d2)
    ray, o = np.array([10.0, 0.0]), np.zeros(2)
    for p2, d2 in (((10.0, -1.0), (0.0, 2.0)), ((0.0, -1.0), (0.0, 2.0)),  # touching the ray's end, its start
                   ((5.0, 0.0), (0.0, 2.0)), ((5.0, -2.0), (0.0, 2.0))):  # starting, ending on the ray
        assert _segments_intersect(o, ray, np.array(p2), np.array(d2))
    assert not _segments_intersect(o, ray, np.array([10.5, -1.0]), np.array([0.0, 2.0]))
    assert not _segments_intersect(o, ray, np.array([0.0, 1.0]), np.array([5.0, 0.0]))  # parallel


def test_short_and_nearly_parallel_crossings_count():
    # a cross product far below 1 (a short segment, or long ones at a shallow angle) still crosses; only a
    # determinant near zero (parallel) is treated as no crossing
    from datatools.sim.safety_rule import _segments_intersect

    ray, o = np.array([10.0, 0.0]), np.zeros(2)
    shallow = np.array([8.0, 0.05])  # det = 10 * 0.05 = 0.5: crossing at 2 deg
    assert _segments_intersect(o, ray, np.array([1.0, -0.025]), shallow)
    assert _segments_intersect(o, np.array([0.5, 0.0]), np.array([0.25, -0.25]), np.array([0.0, 0.5]))


def test_walker_hazard_is_the_segment_against_our_heading_ray_itself():
    # a walker whose segment ends 0.3 m past our heading ray, 9 m ahead: it crosses the ray (0, 0) -> (10, 0);
    # a ray tilted by as little as 0.1 rad towards it would pass above the segment's end
    walker = (9.0, -4.7, np.pi / 2, 1.4, 1)  # segment from y = -7.7 (3 m behind) to y = 0.3 (8 m long)
    assert rule.check(scene_with([walker], speed=0.0))[0] == RULE_PEDESTRIAN
    # the same walker 0.4 m further back: its segment ends 0.1 m short of our ray
    assert rule.check(scene_with([(9.0, -5.1, np.pi / 2, 1.4, 1)], speed=0.0))[0] == RULE_NONE
    # mirrored on our left, walking towards the ray from above
    assert rule.check(scene_with([(9.0, 4.7, -np.pi / 2, 1.4, 1)], speed=0.0))[0] == RULE_PEDESTRIAN


def test_imminent_strip_has_all_four_corners():
    # the strip at 10 m/s: x 2.5..7.5 (bumper to half a second ahead), y -1..1. A standing walker (0.5 m box,
    # no walking segment) just inside each corner is imminent; one just past each far or side edge is not
    fast = 10.0
    for x, y in ((7.2, 0.7), (7.2, -0.7), (2.8, -0.7), (2.8, 0.7)):
        assert rule.check(scene_with([(x, y, 0.0, 0.0, 1)], speed=fast))[0] == RULE_IMMINENT, (x, y)
    for x, y in ((7.9, 0.7), (7.9, -0.7), (2.8, -1.4), (2.8, 1.4), (7.2, 1.4), (7.2, -1.4)):
        assert rule.check(scene_with([(x, y, 0.0, 0.0, 1)], speed=fast))[0] == RULE_NONE, (x, y)
