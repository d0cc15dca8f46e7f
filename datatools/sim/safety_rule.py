"""The hand-written safety rule of TCP / DriveAdapter, applied to any policy's action.

Vehicles: hazard when within max(10 m, 3 |v|) of the ego, inside a 30 deg cone around its heading, and
heading within 60 deg of ours (unless very close to dead ahead: inside 15 deg and the look-ahead).
drivekit's deviations, each from a failure measured on highway-env (SafetyRuleParams restores TCP):
a lateral limit of 2.5 m, the dead-ahead exception only for moving cars, and a 'collision_imminent'
check of the strip our bumper sweeps in 0.5 s.
Pedestrians: hazard when the ego's 10 m heading ray crosses the pedestrian's walking segment (from 3 m
behind it to 8 m ahead). When it fires: steer x 0.5, throttle 0, brake 1 (native accel -1).
Everything is read in the ego frame of the SceneState, so the rule needs no map.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datatools.sim.state import SceneState

RULE_NONE, RULE_VEHICLE, RULE_PEDESTRIAN, RULE_IMMINENT = 0, 1, 2, 3  # schemas.RULE_IDS
KIND_VEHICLE, KIND_PEDESTRIAN, KIND_STATIC = 0, 1, 2


@dataclass
class SafetyRuleParams:
    lookahead_min_m: float = 10.0
    lookahead_time_s: float = 3.0
    cone_deg: float = 30.0
    heading_diff_deg: float = 60.0
    dead_ahead_deg: float = 15.0  # any heading counts this close to dead ahead ...
    # ... if it moves (drivekit): in a turn our heading line sweeps over the oncoming lane, where
    # highway-env's IDM cars stop for us; TCP's rule then waits for them as they wait for us, forever
    dead_ahead_min_speed: float = 0.5
    walker_ray_m: float = 10.0
    walker_back_m: float = 3.0
    walker_ahead_m: float = 8.0
    # drivekit addition: a box inside the strip our front bumper sweeps in this many seconds fires
    # "collision_imminent" whatever the cone says; None turns it off
    imminent_horizon_s: float | None = 0.5
    imminent_margin_m: float = 0.0
    # drivekit addition: ignore vehicles further than this to the side of our heading line. TCP's cone
    # alone reaches 3 s ahead, i.e. 75 m and every car in the next lanes at highway speed, and fired on
    # 100% of the expert's highway steps (bench/sim.py); None gives TCP's rule exactly
    lateral_limit_m: float | None = 2.5


def _segments_intersect(p1, d1, p2, d2) -> bool:
    """Whether segment p1 -> p1 + d1 crosses segment p2 -> p2 + d2 (TCP's get_collision)."""
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < 1e-9:
        return False
    q = p2 - p1
    t = (q[0] * d2[1] - q[1] * d2[0]) / den
    u = (q[0] * d1[1] - q[1] * d1[0]) / den
    return 0.0 <= t <= 1.0 and 0.0 <= u <= 1.0


def _boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quadrilaterals (4, 2)."""
    for poly in (a, b):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


class SafetyRule:
    """apply(scene, native) -> (final native action, fired, rule_id)."""

    def __init__(self, params: SafetyRuleParams | None = None):
        self.p = params or SafetyRuleParams()

    def check(self, scene: SceneState) -> tuple[int, int]:
        """(rule_id, actor id) of the first hazard, (RULE_NONE, -1) when there is none."""
        a, ego, p = scene.actors, scene.ego, self.p
        if len(a) == 0:
            return RULE_NONE, -1
        if p.imminent_horizon_s is not None:
            hit = self._imminent(scene)
            if hit >= 0:
                return RULE_IMMINENT, int(a.ids[hit])
        speed = max(abs(ego.speed), float(np.hypot(ego.vx, ego.vy)))
        reach = max(p.lookahead_min_m, p.lookahead_time_s * speed)
        dist = np.hypot(a.x, a.y)
        angle_to = np.degrees(np.abs(np.arctan2(a.y, a.x)))
        heading_diff = np.degrees(np.abs(np.arctan2(np.sin(a.yaw), np.cos(a.yaw))))
        moving = np.hypot(a.vx, a.vy) >= p.dead_ahead_min_speed
        for i in np.argsort(dist):
            kind = int(a.kind[i])
            if kind == KIND_PEDESTRIAN:
                if self._walker_hazard(a, i):
                    return RULE_PEDESTRIAN, int(a.ids[i])
                continue
            if dist[i] > reach or angle_to[i] > p.cone_deg:
                continue
            if kind == KIND_VEHICLE and heading_diff[i] > p.heading_diff_deg and not (
                    angle_to[i] < p.dead_ahead_deg and dist[i] < reach and moving[i]):
                continue
            if p.lateral_limit_m is not None and abs(a.y[i]) > p.lateral_limit_m:
                continue
            return RULE_VEHICLE, int(a.ids[i])
        return RULE_NONE, -1

    def _walker_hazard(self, a, i) -> bool:
        p = self.p
        speed = float(np.hypot(a.vx[i], a.vy[i]))
        d = np.array([np.cos(a.yaw[i]), np.sin(a.yaw[i])])
        if speed < 0.05:
            d = d * speed
        start = np.array([a.x[i], a.y[i]]) - p.walker_back_m * d
        return _segments_intersect(np.zeros(2), np.array([p.walker_ray_m, 0.0]), start, p.walker_ahead_m * d)

    def _imminent(self, scene: SceneState) -> int:
        """An actor's box inside the strip our front bumper sweeps in the next imminent_horizon_s.

        The strip starts at the bumper and grows with our speed, so two cars standing close never fire
        it (a stopped car beside our bumper would otherwise hold us forever while it waits for us)."""
        ego, a, p = scene.ego, scene.actors, self.p
        reach = max(0.0, ego.speed) * p.imminent_horizon_s
        if reach < 0.05:
            return -1
        front, hw = 0.5 * ego.length, 0.5 * ego.width + p.imminent_margin_m
        strip = np.array([[front + reach, hw], [front + reach, -hw], [front, -hw], [front, hw]])
        corners = a.corners()
        for i in np.flatnonzero(np.hypot(a.x, a.y) < front + reach + 8.0):
            if _boxes_overlap(strip, corners[i]):
                return int(i)
        return -1

    def apply(self, scene: SceneState, native) -> tuple[np.ndarray, bool, int]:
        native = np.asarray(native, dtype=np.float32).reshape(2)
        rule_id, _ = self.check(scene)
        if rule_id == RULE_NONE:
            return native.copy(), False, RULE_NONE
        # throttle 0, brake 1 is native accel -1; the steer is halved
        return np.array([-1.0, 0.5 * float(native[1])], dtype=np.float32), True, rule_id


def only_ap_brake(policy_native, fired: bool) -> bool:
    """DriveAdapter's flag: the rule fired while the policy itself was not braking (its brake <= 0)."""
    return bool(fired) and float(np.asarray(policy_native).reshape(-1)[0]) >= 0.0
