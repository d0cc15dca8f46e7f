"""SceneState: what the simulator exposes per step, in the ISO ego frame (x forward, y left, z up).

highway-env's world frame (y down) is converted once, in datatools/sim, when a SceneState is built;
every consumer (BEV, sensors, expert, rule, collector) reads only these structures.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# lane marking types (highway-env LineType values)
LINE_NONE, LINE_STRIPED, LINE_CONTINUOUS, LINE_CONTINUOUS_LINE = 0, 1, 2, 3


@dataclass
class EgoState:
    x: float  # world ISO frame, metres
    y: float
    yaw: float  # radians, counter-clockwise from world +x
    speed: float  # m/s, signed along heading
    vx: float  # ego frame velocity
    vy: float
    ax: float  # ego frame acceleration
    ay: float
    yaw_rate: float  # rad/s
    length: float = 5.0
    width: float = 2.0
    height: float = 1.5

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw], dtype=np.float64)


@dataclass
class Actors:
    """N actors as parallel arrays. Position/yaw/velocity in the frame named by `frame`."""

    ids: np.ndarray  # (N,) int64, stable across steps of an episode
    kind: np.ndarray  # (N,) int8: 0 vehicle, 1 pedestrian, 2 static obstacle
    x: np.ndarray  # (N,) float64 centre
    y: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    vx: np.ndarray  # velocity components in `frame`
    vy: np.ndarray
    frame: str = "ego"

    @staticmethod
    def empty(frame: str = "ego") -> "Actors":
        z = np.zeros(0)
        return Actors(np.zeros(0, np.int64), np.zeros(0, np.int8), z, z, z, z, z, z, z, z, frame)

    def __len__(self) -> int:
        return len(self.ids)

    def corners(self) -> np.ndarray:
        """(N, 4, 2) box corners (front-left, front-right, rear-right, rear-left) in `frame`."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)  # (4,2) in (l, w) units
        lx = local[None, :, 0] * hl[:, None]
        ly = local[None, :, 1] * hw[:, None]
        px = self.x[:, None] + c[:, None] * lx - s[:, None] * ly
        py = self.y[:, None] + s[:, None] * lx + c[:, None] * ly
        return np.stack([px, py], -1)


@dataclass
class Lane:
    lane_id: tuple  # (from_node, to_node, index) in the lane graph
    centerline: np.ndarray  # (M, 2) world ISO frame
    left: np.ndarray  # (M, 2) left border
    right: np.ndarray  # (M, 2) right border
    width: float
    line_types: tuple[int, int]  # (left, right) marking types, LINE_* constants


@dataclass
class MapGeometry:
    """Static road geometry of one map in the world ISO frame; built once per map and cached."""

    lanes: list[Lane]
    name: str = ""
    bounds: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # xmin, ymin, xmax, ymax

    def lane(self, lane_id: tuple) -> Lane:
        for ln in self.lanes:
            if ln.lane_id == lane_id:
                return ln
        raise KeyError(lane_id)


@dataclass
class SceneState:
    step: int
    t_ns: int
    ego: EgoState
    actors: Actors  # ego frame
    actors_world: Actors  # world ISO frame (for history rasters and world-fixed sensors)
    map: MapGeometry  # world frame, static
    route_world: np.ndarray  # (K, 2) full route polyline from reset, world frame
    route: np.ndarray  # (K', 2) remaining route polyline, ego frame
    route_length_m: float
    route_progress_m: float
    command: int  # schemas.COMMANDS
    target_point: np.ndarray  # (2,) ego frame
    collision: bool = False
    off_road: bool = False
    stuck: bool = False
    done: bool = False
    scenario: str = ""
    seed: int = 0
    extras: dict = field(default_factory=dict)
    # added by datatools/sim (all optional, so hand-built states stay valid)
    speed_limit: float = 0.0  # m/s cruise speed of the route (the scenario's target speed); 0 = unknown
    outcome: str = "running"  # schemas.OUTCOMES; not "running" exactly when done
    # privileged intent: per actors_world entry, the (P, 2) world-frame polyline it plans to drive,
    # starting at its centre (a single point for static obstacles); None when unknown
    actor_paths: list | None = None
    # (J, 2) route arc-length intervals [start, end) where the route runs through a junction (the lane
    # entering it starts at the stop line); empty when the route crosses none
    route_junctions: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def route_completion(self) -> float:
        return 0.0 if self.route_length_m <= 0 else float(min(1.0, self.route_progress_m / self.route_length_m))

    def world_to_ego(self, pts: np.ndarray) -> np.ndarray:
        return world_to_ego(pts, self.ego.x, self.ego.y, self.ego.yaw)


def world_to_ego(pts: np.ndarray, ex: float, ey: float, eyaw: float) -> np.ndarray:
    """(..., 2) world ISO points -> ego frame."""
    pts = np.asarray(pts, dtype=np.float64)
    c, s = np.cos(eyaw), np.sin(eyaw)
    dx, dy = pts[..., 0] - ex, pts[..., 1] - ey
    return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def ego_to_world(pts: np.ndarray, ex: float, ey: float, eyaw: float) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    c, s = np.cos(eyaw), np.sin(eyaw)
    return np.stack([ex + c * pts[..., 0] - s * pts[..., 1], ey + s * pts[..., 0] + c * pts[..., 1]], -1)


def actors_to_ego(a: Actors, ex: float, ey: float, eyaw: float) -> Actors:
    xy = world_to_ego(np.stack([a.x, a.y], -1), ex, ey, eyaw)
    c, s = np.cos(eyaw), np.sin(eyaw)
    return Actors(a.ids, a.kind, xy[:, 0] if len(a) else a.x, xy[:, 1] if len(a) else a.y,
                  np.arctan2(np.sin(a.yaw - eyaw), np.cos(a.yaw - eyaw)), a.length, a.width, a.height,
                  c * a.vx + s * a.vy, -s * a.vx + c * a.vy, "ego")
