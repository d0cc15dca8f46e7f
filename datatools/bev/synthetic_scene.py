"""Hand-built SceneStates with known geometry, for tests and benchmarks of the rasteriser and sensors."""
from __future__ import annotations

import numpy as np

from datatools.sim.state import (LINE_CONTINUOUS_LINE, LINE_STRIPED, Actors, EgoState, Lane, MapGeometry, SceneState,
                                 actors_to_ego, world_to_ego)


def straight_lane(lane_id: tuple, start: tuple[float, float], heading: float, length: float, width: float,
                  line_types: tuple[int, int], step_m: float = 2.0) -> Lane:
    n = max(2, int(round(length / step_m)) + 1)
    s = np.linspace(0.0, length, n)
    d = np.array([np.cos(heading), np.sin(heading)])
    left_dir = np.array([-d[1], d[0]])
    centre = np.asarray(start, np.float64)[None] + s[:, None] * d[None]
    return Lane(lane_id, centre, centre + left_dir * width / 2, centre - left_dir * width / 2, width, line_types)


def straight_road(lanes: int = 3, length: float = 400.0, width: float = 4.0, x0: float = -100.0,
                  name: str = "straight") -> MapGeometry:
    """`lanes` parallel lanes along world +x, lane 0 centred on y = 0, the others to its right (y < 0)."""
    out = []
    for i in range(lanes):
        left = LINE_CONTINUOUS_LINE if i == 0 else LINE_STRIPED
        right = LINE_CONTINUOUS_LINE if i == lanes - 1 else 0  # the next lane's left line marks the shared border
        out.append(straight_lane(("a", "b", i), (x0, -i * width), 0.0, length, width, (left, right)))
    geo = MapGeometry(out, name=name)
    allpts = np.concatenate([np.concatenate([ln.left, ln.right]) for ln in out])
    geo.bounds = (*allpts.min(0), *allpts.max(0))
    return geo


def crossing(length: float = 120.0, width: float = 4.0, name: str = "crossing") -> MapGeometry:
    """Two one-lane roads crossing at the origin: the overlap a junction makes."""
    a = straight_lane(("w", "e", 0), (-length / 2, 0.0), 0.0, length, width, (LINE_CONTINUOUS_LINE, LINE_CONTINUOUS_LINE))
    b = straight_lane(("s", "n", 0), (0.0, -length / 2), np.pi / 2, length, width, (LINE_CONTINUOUS_LINE, LINE_CONTINUOUS_LINE))
    geo = MapGeometry([a, b], name=name)
    geo.bounds = (-length / 2 - width, -length / 2 - width, length / 2 + width, length / 2 + width)
    return geo


def make_actors(rows: list[tuple], frame: str = "world") -> Actors:
    """rows of (id, kind, x, y, yaw, length, width, height, vx, vy)."""
    if not rows:
        return Actors.empty(frame)
    a = np.array(rows, dtype=np.float64)
    return Actors(a[:, 0].astype(np.int64), a[:, 1].astype(np.int8), a[:, 2], a[:, 3], a[:, 4], a[:, 5], a[:, 6],
                  a[:, 7], a[:, 8], a[:, 9], frame)


def make_scene(geometry: MapGeometry, ego_pose=(0.0, 0.0, 0.0), actors_world: Actors | None = None,
               route_world: np.ndarray | None = None, step: int = 0, speed: float = 10.0,
               yaw_rate: float = 0.0, ax: float = 0.0, ay: float = 0.0) -> SceneState:
    ex, ey, eyaw = (float(v) for v in ego_pose)
    actors_world = actors_world if actors_world is not None else Actors.empty("world")
    if route_world is None:
        route_world = np.stack([ex + np.cos(eyaw) * np.arange(0, 200, 2.0), ey + np.sin(eyaw) * np.arange(0, 200, 2.0)], -1)
    route_ego = world_to_ego(route_world, ex, ey, eyaw)
    ego = EgoState(ex, ey, eyaw, speed, speed, 0.0, ax, ay, yaw_rate)
    return SceneState(step=step, t_ns=step * 100_000_000, ego=ego, actors=actors_to_ego(actors_world, ex, ey, eyaw),
                      actors_world=actors_world, map=geometry, route_world=route_world, route=route_ego,
                      route_length_m=200.0, route_progress_m=0.0, command=0, target_point=route_ego[min(5, len(route_ego) - 1)],
                      scenario="synthetic", seed=0)


def busy_highway_scene(n_actors: int = 20, seed: int = 0, step: int = 0, ego_x: float = 0.0) -> SceneState:
    """A 4-lane straight road with n_actors vehicles in free 10 m slots from 30 m behind to 60 m ahead."""
    rng = np.random.default_rng(seed)
    slots = [(lane, x) for lane in range(4) for x in np.arange(-30.0, 61.0, 10.0) if not (lane == 1 and x == 0)]
    rows = []
    for i, k in enumerate(rng.permutation(len(slots))[:n_actors]):
        lane, x = slots[k]
        rows.append((i + 1, 0, ego_x + x + rng.uniform(-2, 2), -4.0 * lane + rng.normal(0, 0.3), rng.normal(0, 0.05),
                     5.0, 2.0, 1.5, 20.0, 0.0))
    return make_scene(_BUSY_ROAD, (ego_x, -4.0, 0.02), make_actors(rows), step=step, speed=20.0)


_BUSY_ROAD = straight_road(lanes=4, length=2000.0, x0=-500.0, name="busy-highway")
