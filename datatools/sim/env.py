"""DrivingSim: one highway-env environment with a route, driven by native (accel, steer) actions.

The wrapped environments are highway-env's own, made quiet: continuous control with an ego that
never reverses, no rewards (roundabout-v0's reward crashes under continuous actions), no observation
work, no termination of their own. Episode ends, route, command and every coordinate of the
``SceneState`` are decided here, in the ISO frame.

Traffic changes against stock highway-env, each for a failure seen in its episodes: IDM drivers see
leaders on the next lane (else they rear-end a car entering a junction), never reverse, and other cars
that crashed among themselves or stand gridlocked in a junction are taken off the road after a few
seconds (ScenarioConfig.clear_crashed_s / clear_stalled_s). The intersection's spawn chance is per second,
not per policy step.
"""
from __future__ import annotations

import numpy as np
from highway_env.envs.highway_env import HighwayEnvFast
from highway_env.envs.intersection_env import ContinuousIntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import Obstacle

from datatools.sim.geometry import point_at, project
from datatools.sim.roadmap import RoadMap, RoutePlan, to_iso
from datatools.sim.scenario_config import ScenarioConfig
from datatools.sim.state import Actors, EgoState, SceneState, actors_to_ego, world_to_ego
from datatools.sim.vehicles import EgoContinuousAction, HighwayIDMVehicle, JunctionIDMVehicle, class_path
from schemas.errors import DrivekitError

MAX_STEER_RAD = np.pi / 4  # native steer 1.0 = this front-wheel angle (same in every family)
MAX_ACCEL = 5.0  # native accel 1.0 = this many m/s^2 (brake -1.0 = -MAX_ACCEL)
WHEELBASE_M = 5.0  # highway-env's kinematic bicycle uses the vehicle length
PROGRESS_EPS_M = 0.5  # progress smaller than this does not reset the stuck timer
ROUTE_END_TOL_M = 1.0
PATH_HORIZON_S = 6.0


class SimError(DrivekitError):
    """The simulator was used out of order (step before reset, step after done)."""


class _Quiet:
    """Mixin: continuous EgoVehicle control, no reward, no observation, no termination of its own."""

    def define_spaces(self) -> None:
        super().define_spaces()
        cfg = {k: v for k, v in self.config["action"].items() if k != "type"}
        self.action_type = EgoContinuousAction(self, **cfg)
        self.action_space = self.action_type.space()

    def _reward(self, action) -> float:
        return 0.0

    def _rewards(self, action) -> dict:
        return {}

    def _info(self, obs, action=None) -> dict:
        return {}

    def _is_terminated(self) -> bool:
        return False

    def _is_truncated(self) -> bool:
        return False


class HighwaySimEnv(_Quiet, HighwayEnvFast):
    def _create_road(self) -> None:
        self.road = Road(
            network=RoadNetwork.straight_road_network(self.config["lanes_count"], length=self.config["road_length"],
                                                      speed_limit=30),
            np_random=self.np_random, record_history=False)


class MergeSimEnv(_Quiet, MergeEnv):
    pass


class IntersectionSimEnv(_Quiet, ContinuousIntersectionEnv):
    pass


class RoundaboutSimEnv(_Quiet, RoundaboutEnv):
    pass


ENV_CLASSES = {"highway": HighwaySimEnv, "merge": MergeSimEnv, "roundabout": RoundaboutSimEnv,
               "intersection-left": IntersectionSimEnv, "intersection-right": IntersectionSimEnv,
               "intersection-straight": IntersectionSimEnv}


def env_config(cfg: ScenarioConfig) -> dict:
    c = {
        "observation": {"type": "AttributesObservation", "attributes": []},
        "action": {"type": "ContinuousAction", "acceleration_range": [-MAX_ACCEL, MAX_ACCEL],
                   "steering_range": [-MAX_STEER_RAD, MAX_STEER_RAD], "longitudinal": True, "lateral": True,
                   "dynamical": False, "clip": True},
        "simulation_frequency": cfg.sim_hz,
        "policy_frequency": cfg.policy_hz,
        "duration": 1e9,  # episode ends are decided by DrivingSim
        "offscreen_rendering": True,
        "other_vehicles_type": class_path(HighwayIDMVehicle),
        # IDM drivers see leaders on the next lane too; without it they run into the back of a car that
        # has just entered a junction (highway-env 1.12's fix, off by default for compatibility)
        "neighbour_vehicles_connected_lanes": True,
    }
    if cfg.family == "highway":
        c.update(lanes_count=cfg.lanes_count, vehicles_density=cfg.density, road_length=cfg.road_length_m)
        if cfg.vehicles_count is not None:
            c["vehicles_count"] = cfg.vehicles_count
    elif cfg.family.startswith("intersection"):
        c.update(destination=cfg.route_destination, other_vehicles_type=class_path(JunctionIDMVehicle))
        if cfg.vehicles_count is not None:
            c["initial_vehicle_count"] = cfg.vehicles_count
        per_s = 0.6 if cfg.spawn_probability is None else cfg.spawn_probability
        c["spawn_probability"] = 1.0 - (1.0 - per_s) ** (1.0 / cfg.policy_hz)
    c.update(cfg.env)
    return c


class DrivingSim:
    """reset(seed) -> SceneState; step(native_action) -> SceneState, until state.done."""

    def __init__(self, config: ScenarioConfig, seed: int = 0):
        self.config = config
        self.scenario = config.name
        self.seed = int(seed)
        self.policy_hz = config.policy_hz
        self.dt = 1.0 / config.policy_hz
        self._env = ENV_CLASSES[config.family](config=env_config(config), render_mode=None)
        self.road_map: RoadMap | None = None
        self.route: RoutePlan | None = None
        self.state: SceneState | None = None
        self._ids: dict[int, int] = {}

    # ------------------------------------------------------------------ public
    @property
    def route_length_m(self) -> float:
        if self.route is None:
            raise SimError("call reset() before reading route_length_m")
        return self.route.length_m

    @property
    def outcome(self) -> str:
        return "running" if self.state is None else self.state.outcome

    @property
    def done(self) -> bool:
        return self.state is not None and self.state.done

    @property
    def env(self):
        """The wrapped highway-env environment (read it; drive it only through step())."""
        return self._env

    def reset(self, seed: int | None = None) -> SceneState:
        if seed is not None:
            self.seed = int(seed)
        self._env.reset(seed=self.seed)
        ego = self._env.vehicle
        if self.config.ego_speed is not None:
            ego.speed = float(self.config.ego_speed)
        self._ids = {}
        self._crash_t: dict[int, float] = {}
        self._stall_t: dict[int, float] = {}
        self.road_map = RoadMap.of(self._env.road.network, self.config.family)
        lane = self._env.road.network.get_lane(ego.lane_index)
        s0 = lane.local_coordinates(ego.position)[0]
        self.route = self.road_map.plan_route(ego.lane_index, s0, self.config.route_destination,
                                              self.config.route_length_m)
        self._step = 0
        self._seg = 0
        self._progress = 0.0
        self._last_progress_t = 0.0
        self._progress_mark = 0.0
        self._prev = (ego.speed, -ego.heading)
        self.state = None
        self.state = self._scene(ax=0.0, yaw_rate=0.0)
        return self.state

    def step(self, native_action) -> SceneState:
        if self.state is None:
            raise SimError("call reset() before step()")
        if self.state.done:
            raise SimError(f"the episode is over ({self.state.outcome}); call reset()")
        a = np.asarray(native_action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise SimError(f"native action must be 2 finite numbers (accel, steer), got {native_action!r}")
        a = np.clip(a, -1.0, 1.0)
        # highway-env steers in its y-down frame: positive steering turns right there
        self._env.step(np.array([a[0], -a[1]], dtype=np.float32))
        self._step += 1
        self._clear_crashed()
        ego = self._env.vehicle
        speed0, yaw0 = self._prev
        yaw = -ego.heading
        ax = (ego.speed - speed0) / self.dt
        yaw_rate = float(np.arctan2(np.sin(yaw - yaw0), np.cos(yaw - yaw0))) / self.dt
        self._prev = (ego.speed, yaw)
        self.state = self._scene(ax=ax, yaw_rate=yaw_rate)
        return self.state

    def _clear_crashed(self) -> None:
        """Take other vehicles off the road that crashed among themselves or stand gridlocked in a junction."""
        crash_limit, stall_limit = self.config.clear_crashed_s, self.config.clear_stalled_s
        ego = self._env.vehicle
        if ego.crashed or (crash_limit is None and stall_limit is None):
            return
        t = self._step * self.dt
        keep = []
        for v in self._env.road.vehicles:
            if v is not ego:
                if v.crashed and crash_limit is not None:
                    if t - self._crash_t.setdefault(id(v), t) >= crash_limit:
                        continue
                elif stall_limit is not None and abs(v.speed) < 0.1 and self._in_junction(v):
                    if t - self._stall_t.setdefault(id(v), t) >= stall_limit:
                        continue
                else:
                    self._stall_t.pop(id(v), None)
            keep.append(v)
        if len(keep) != len(self._env.road.vehicles):
            self._env.road.vehicles = keep

    def _in_junction(self, v) -> bool:
        a, b = v.lane_index[0], v.lane_index[1]
        return self.road_map.is_junction_node(a) and self.road_map.is_junction_node(b)

    def close(self) -> None:
        self._env.close()

    # ------------------------------------------------------------------ state
    def _actor_id(self, obj) -> int:
        key = id(obj)
        if key not in self._ids:
            self._ids[key] = len(self._ids) + 1
        return self._ids[key]

    def _actors_world(self) -> tuple[Actors, list[np.ndarray]]:
        ego = self._env.vehicle
        objs = [v for v in self._env.road.vehicles if v is not ego] + list(self._env.road.objects)
        n = len(objs)
        if n == 0:
            return Actors.empty("world"), []
        ids = np.array([self._actor_id(o) for o in objs], np.int64)
        kind = np.array([2 if isinstance(o, Obstacle) or not hasattr(o, "action") else 0 for o in objs], np.int8)
        pos = to_iso(np.array([o.position for o in objs]))
        yaw = -np.array([o.heading for o in objs], np.float64)
        speed = np.array([o.speed for o in objs], np.float64)
        length = np.array([o.LENGTH for o in objs], np.float64)
        width = np.array([o.WIDTH for o in objs], np.float64)
        actors = Actors(ids, kind, pos[:, 0].copy(), pos[:, 1].copy(), yaw, length, width,
                        np.full(n, 1.5), speed * np.cos(yaw), speed * np.sin(yaw), "world")
        paths = []
        for o, k, v in zip(objs, kind, speed):
            if k == 2:
                paths.append(to_iso(o.position)[None])
            else:
                paths.append(self.road_map.path_ahead(o, max(10.0, abs(v) * PATH_HORIZON_S)))
        return actors, paths

    def _off_road(self, ego) -> bool:
        m = self.config.offroad_margin_m
        if ego.lane is not None and ego.lane.on_lane(ego.position, margin=m):
            return False
        return not any(ln.on_lane(ego.position, margin=m) for ln in self._env.road.network.lanes_list())

    def _scene(self, ax: float, yaw_rate: float) -> SceneState:
        env, cfg, route = self._env, self.config, self.route
        ego = env.vehicle
        x, y = float(ego.position[0]), -float(ego.position[1])
        yaw = float(-ego.heading)
        beta = float(np.arctan(0.5 * np.tan(ego.action["steering"])))
        speed = float(ego.speed)
        ego_state = EgoState(x=x, y=y, yaw=yaw, speed=speed, vx=speed * np.cos(beta), vy=-speed * np.sin(beta),
                             ax=float(ax), ay=speed * yaw_rate, yaw_rate=float(yaw_rate),
                             length=float(ego.LENGTH), width=float(ego.WIDTH))
        actors_world, paths = self._actors_world()
        actors = actors_to_ego(actors_world, x, y, yaw) if len(actors_world) else Actors.empty("ego")

        # progress: project the ego on the route near where it was, never backwards
        pts, s_cum = route.polyline, route.s_cum
        s, _, seg = project(pts, s_cum, np.array([x, y]), lo=self._seg - 5, hi=self._seg + 60)
        self._seg = seg
        t = self._step * self.dt
        if s > self._progress_mark + PROGRESS_EPS_M:
            self._last_progress_t, self._progress_mark = t, s
        if s > self._progress:
            self._progress = s
        remaining = np.concatenate([point_at(pts, s_cum, s)[None], pts[seg + 1:]])
        target = world_to_ego(point_at(pts, s_cum, s + cfg.target_ahead_m), x, y, yaw)

        collision = bool(ego.crashed)
        extras = {}
        if collision:
            hit = [o for o in env.road.vehicles + env.road.objects if o is not ego and o.crashed]
            if hit:
                other = min(hit, key=lambda o: float(np.linalg.norm(o.position - ego.position)))
                extras["collided_with"] = "obstacle" if isinstance(other, Obstacle) else "vehicle"
                extras["collided_with_id"] = self._actor_id(other)
        off_road = self._off_road(ego)
        success = self._progress >= route.length_m - ROUTE_END_TOL_M
        if success:
            self._progress = route.length_m  # within tolerance of the end counts as the whole route
        stuck = t - self._last_progress_t >= cfg.stuck_s
        timeout = self._step >= cfg.max_steps
        outcome = ("collision" if collision else "off_road" if off_road else "success" if success
                   else "stuck" if stuck else "timeout" if timeout else "running")
        return SceneState(
            step=self._step, t_ns=int(round(self._step * 1e9 / cfg.policy_hz)), ego=ego_state,
            actors=actors, actors_world=actors_world, map=self.road_map.geometry,
            route_world=route.polyline, route=world_to_ego(remaining, x, y, yaw),
            route_length_m=route.length_m, route_progress_m=float(min(self._progress, route.length_m)),
            command=route.command_at(s), target_point=target, collision=collision, off_road=off_road,
            stuck=stuck, done=outcome != "running", scenario=cfg.name, seed=self.seed,
            extras=extras, speed_limit=float(cfg.target_speed), outcome=outcome, actor_paths=paths, route_junctions=route.junctions)
