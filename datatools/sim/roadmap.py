"""The lane graph of a highway-env road in the ISO world frame: map geometry, routes, commands, paths.

highway-env's world has y pointing down; every point leaves this module as (x, -y) and every heading as
-heading, so nothing downstream ever sees the screen frame. A ``RoadMap`` is built once per road network
(keyed by the lanes' own configuration) and cached for the life of the process.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork

from datatools.sim.geometry import arc_length, drop_duplicates, headings, resample, wrap_angle
from datatools.sim.state import Lane, MapGeometry
from schemas.errors import DrivekitError

STRAIGHT_STEP_M = 2.0  # border sampling of straight lanes (exact anyway, but consumers chunk polylines)
CURVED_STEP_M = 1.0
ROUTE_STEP_M = 1.0
TURN_THRESHOLD_RAD = np.radians(30.0)
COMMAND_LEAD_M = 20.0  # a junction command starts this far before the junction

CMD_FOLLOW, CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT = 0, 1, 2, 3  # schemas.COMMANDS


class RouteError(DrivekitError):
    """No route exists on the lane graph to the requested destination."""


def to_iso(pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    return pts * np.array([1.0, -1.0])


def _lane_samples(lane, lateral: float) -> np.ndarray:
    step = STRAIGHT_STEP_M if type(lane) is StraightLane else CURVED_STEP_M
    n = max(int(np.ceil(lane.length / step)), 1)
    s = np.linspace(0.0, lane.length, n + 1)
    return to_iso(np.array([lane.position(si, lateral) for si in s]))


def network_signature(network: RoadNetwork) -> str:
    items = []
    for lane_id, lane in network.lanes_dict().items():
        items.append([list(lane_id), type(lane).__name__, lane.to_config().get("config", {})])
    blob = json.dumps(items, default=lambda o: np.asarray(o).tolist(), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class RoutePlan:
    lane_ids: list[tuple]  # lanes of the lane graph, in driving order
    lane_start_s: np.ndarray  # route arc length where each lane starts (the first may be negative)
    polyline: np.ndarray  # (K, 2) world ISO, resampled at ROUTE_STEP_M, starting at the ego
    s_cum: np.ndarray  # (K,)
    maneuvers: list[tuple[float, float, int]]  # (s_from, s_to, command) windows on the route
    junctions: np.ndarray = None  # (J, 2) [s_in, s_out] of the route's runs through junctions

    @property
    def length_m(self) -> float:
        return float(self.s_cum[-1]) if len(self.s_cum) else 0.0

    def command_at(self, s: float) -> int:
        for s0, s1, cmd in self.maneuvers:
            if s0 <= s <= s1:
                return cmd
        return CMD_FOLLOW


class RoadMap:
    """Lane graph + geometry of one road network (static), shared by every episode on that map."""

    _cache: dict[str, "RoadMap"] = {}

    def __init__(self, network: RoadNetwork, name: str):
        self.network = network
        self.centres: dict[tuple, np.ndarray] = {}
        self.centres_s: dict[tuple, np.ndarray] = {}
        lanes = []
        for lane_id, lane in network.lanes_dict().items():
            lane_id = (lane_id[0], lane_id[1], int(lane_id[2]))
            c = _lane_samples(lane, 0.0)
            w = float(lane.width_at(0.0))
            lanes.append(Lane(lane_id, c, _lane_samples(lane, -w / 2), _lane_samples(lane, w / 2), w,
                              (int(lane.line_types[0]), int(lane.line_types[1]))))
            self.centres[lane_id] = c
            self.centres_s[lane_id] = arc_length(c)
        pts = np.concatenate([np.concatenate([ln.left, ln.right]) for ln in lanes])
        bounds = (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))
        self.geometry = MapGeometry(lanes=lanes, name=name, bounds=bounds)
        self.out_roads = {a: list(tos.keys()) for a, tos in network.graph.items()}
        self.in_degree: dict[str, int] = {}
        for a, tos in network.graph.items():
            for b in tos:
                self.in_degree[b] = self.in_degree.get(b, 0) + 1

    @classmethod
    def of(cls, network: RoadNetwork, family: str) -> "RoadMap":
        sig = network_signature(network)
        rm = cls._cache.get(sig)
        if rm is None:
            rm = cls._cache[sig] = cls(network, f"{family}-{sig[:8]}")
        else:
            rm.network = network  # same geometry; keep the live network for lane look-ups
        return rm

    # ------------------------------------------------------------------ lane graph
    def is_junction_node(self, node: str) -> bool:
        return self.in_degree.get(node, 0) > 1 or len(self.out_roads.get(node, ())) > 1

    def next_lane_id(self, lane_id: tuple, next_to: str, next_index: int | None = None) -> tuple:
        """The lane of road (lane_id.to -> next_to) that continues lane_id (highway-env's own rule)."""
        _from, _to, idx = lane_id
        lanes = self.network.graph[_to][next_to]
        if next_index is not None and next_index < len(lanes):
            return (_to, next_to, int(next_index))
        if len(lanes) == len(self.network.graph[_from][_to]):
            return (_to, next_to, int(idx))
        end = self.network.get_lane(lane_id).position(self.network.get_lane(lane_id).length, 0)
        best = min(range(len(lanes)), key=lambda i: lanes[i].distance(end))
        return (_to, next_to, int(best))

    # ------------------------------------------------------------------ routes
    def plan_route(self, start_lane: tuple, start_s: float, destination: str | None,
                   max_length_m: float | None = None) -> RoutePlan:
        """Shortest path on the lane graph from a position on start_lane to the end of `destination`."""
        start_lane = (start_lane[0], start_lane[1], int(start_lane[2]))
        lane_ids = [start_lane]
        if destination is not None and destination != start_lane[1]:
            if destination not in self.in_degree:
                raise RouteError(f"destination node {destination!r} is not in the lane graph "
                                 f"(nodes: {', '.join(sorted(self.in_degree))})")
            nodes = self.network.shortest_path(start_lane[1], destination)
            if not nodes:
                raise RouteError(f"no route from lane {start_lane} to node {destination!r}")
            for a, b in zip(nodes[:-1], nodes[1:]):
                lane_ids.append(self.next_lane_id(lane_ids[-1], b))
        parts, starts, offset = [], [], -float(start_s)
        for k, lid in enumerate(lane_ids):
            c, cs = self.centres[lid], self.centres_s[lid]
            if k == 0:
                i0 = int(np.searchsorted(cs, start_s, side="right"))
                head = self.network.get_lane(lid).position(start_s, 0)
                c = np.concatenate([to_iso(head)[None], c[i0:]])
            parts.append(c)
            starts.append(offset)
            offset += float(cs[-1])
        poly = drop_duplicates(np.concatenate(parts))
        poly = resample(poly, ROUTE_STEP_M)
        s_cum = arc_length(poly)
        if max_length_m is not None and s_cum[-1] > max_length_m:
            k = int(np.searchsorted(s_cum, max_length_m))
            poly, s_cum = poly[:k + 1], s_cum[:k + 1]
        plan = RoutePlan(lane_ids, np.array(starts), poly, s_cum, [])
        plan.maneuvers = self._maneuvers(plan)
        return plan

    def _maneuvers(self, plan: RoutePlan) -> list[tuple[float, float, int]]:
        """Junction maneuvers of a route: runs of lanes between junction nodes that contain a choice.

        The command (left/right/straight) is the heading change from the start of the lane entering the
        junction to the end of the lane leaving it, so a roundabout passed straight reads 'straight' even
        though its ring curves both ways.
        """
        ids = plan.lane_ids
        junctions = []
        inside = [self.is_junction_node(a) and self.is_junction_node(b) for a, b, _ in ids]
        out, k = [], 0
        while k < len(ids):
            if not inside[k]:
                k += 1
                continue
            j = k
            while j + 1 < len(ids) and inside[j + 1]:
                j += 1
            nodes = [ids[i][0] for i in range(k, j + 1)] + [ids[j][1]]
            if any(len(self.out_roads.get(n, ())) > 1 for n in nodes):
                before = ids[k - 1] if k > 0 else ids[k]
                after = ids[j + 1] if j + 1 < len(ids) else ids[j]
                h0 = headings(self.centres[before][:2])[0]
                h1 = headings(self.centres[after][-2:])[0]
                dh = float(wrap_angle(h1 - h0))
                cmd = CMD_LEFT if dh > TURN_THRESHOLD_RAD else CMD_RIGHT if dh < -TURN_THRESHOLD_RAD else CMD_STRAIGHT
                s_in = float(plan.lane_start_s[k])
                s_to = float(plan.lane_start_s[j] + self.centres_s[ids[j]][-1])
                out.append((s_in - COMMAND_LEAD_M, s_to, cmd))
                junctions.append((s_in, s_to))
            k = j + 1
        plan.junctions = np.array(junctions, dtype=np.float64).reshape(-1, 2)
        return out

    # ------------------------------------------------------------------ other vehicles' intent
    def path_ahead(self, vehicle, length_m: float) -> np.ndarray:
        """(P, 2) world ISO polyline a vehicle is going to drive: its (target) lane, then its planned route.

        Read from the simulator's own plan without touching it (highway-env's next_lane mutates routes).
        """
        pos = to_iso(vehicle.position)
        lane_id = getattr(vehicle, "target_lane_index", None) or vehicle.lane_index
        if lane_id is None or lane_id[2] is None:
            return pos[None]
        lane_id = (lane_id[0], lane_id[1], int(lane_id[2]))
        lane = self.network.get_lane(lane_id)
        s = lane.local_coordinates(vehicle.position)[0]
        if lane_id != vehicle.lane_index:
            s += max(5.0, 1.0 * vehicle.speed)  # a lane change joins the target lane about a second ahead
        route = [r for r in (getattr(vehicle, "route", None) or [])]
        parts, total = [pos[None]], 0.0
        while True:
            c, cs = self.centres[lane_id], self.centres_s[lane_id]
            i0 = int(np.searchsorted(cs, s, side="right"))
            if i0 < len(c):
                parts.append(c[i0:])
                total += float(cs[-1] - max(s, 0.0))
            if total >= length_m:
                break
            nxt = None
            for k, r in enumerate(route):
                if r[0] == lane_id[1]:
                    nxt = r
                    route = route[k + 1:]
                    break
            outs = self.out_roads.get(lane_id[1], [])
            if nxt is not None and nxt[1] in self.network.graph.get(lane_id[1], {}):
                lane_id = self.next_lane_id(lane_id, nxt[1], nxt[2])
            elif len(outs) == 1:
                lane_id = self.next_lane_id(lane_id, outs[0])
            else:
                break  # no plan and a choice ahead: intent unknown beyond this lane
            s = 0.0
        path = drop_duplicates(np.concatenate(parts))
        cs = arc_length(path)
        if cs[-1] > length_m:
            k = int(np.searchsorted(cs, length_m))
            path = path[:k + 1]
        return path
