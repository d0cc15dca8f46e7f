"""The collection loop: scenario -> sim step -> BEV + history -> sensors -> policy -> safety rule -> Frame -> writer.

The policy acts at every policy step; every `store_every`-th step is stored (default 5: 2 Hz at a 10 Hz
policy, as the paper). Each frame records the policy's own action beside the final one after the rule, so the
override mask can be recomputed under another definition.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, asdict
from typing import Callable

import numpy as np

from schemas import FrameSchema, FrameSchemaConfig, native_to_triple
from schemas.errors import DrivekitError
from datatools.collect.plan import EpisodePlan
from datatools.sim.policy import Observation, Policy, PolicyOutput, sensor_only
from datatools.store.base import EpisodeMeta, EpisodeOutcome
from schemas.frame import OBJECT_COLUMNS
from datatools.sensors import EgoSensors
from datatools.bev import BevRasterizer
from datatools.sim.safety_rule import SafetyRule
from datatools.bev import BevHistory
from datatools.sensors import SensorSuite
from datatools.sim.scenarios import make_scenario
from datatools.sensors.imu import measurements as roach_measurements
from datatools.bev.route import route_waypoints

COLLECTOR_VERSION = 1


@dataclass
class CollectConfig:
    store_every: int = 5
    max_steps: int | None = None  # None: the scenario's own duration
    noise_std: float = 0.0  # std of Gaussian noise on the applied native action (Roach/TCP style)
    noise_episode_fraction: float = 0.0  # share of episodes driven with noise (by a seeded draw)
    # 0: the noise is drawn afresh every policy step; > 0: an Ornstein-Uhlenbeck process with this time constant
    # in seconds (same per-step std), so the car drifts off its line for about that long and the policy's
    # labels show how it recovers (DART-style data)
    noise_correlation_s: float = 0.0
    label_with_expert: bool = False  # DAgger: the expert labels every stored state
    use_rule: bool = True
    sensors: bool = True  # False: privileged-only frames (no cameras / LiDAR) for fast teacher data
    schema: FrameSchemaConfig = field(default_factory=FrameSchemaConfig)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["schema"] = self.schema.to_dict()
        if not d["noise_correlation_s"]:  # datasets collected before the option record no such key
            del d["noise_correlation_s"]
        return d


class FrameSink:
    """What the loop writes into (a DatasetWriter, or NullSink for overhead measurements)."""

    def begin_episode(self, meta: EpisodeMeta) -> None: ...
    def write_frame(self, frame: dict) -> None: ...
    def end_episode(self, outcome: EpisodeOutcome) -> None: ...
    def abort_episode(self) -> None: ...


class NullSink(FrameSink):
    def __init__(self):
        self.frames = 0

    def write_frame(self, frame: dict) -> None:
        self.frames += 1


def objects_table(actors, rows: int) -> np.ndarray:
    """The privileged `objects` field: other road users (ego frame), nearest first, padded with zero rows."""

    out = np.zeros((rows, len(OBJECT_COLUMNS)), np.float32)
    n = len(actors)
    if n == 0 or rows == 0:
        return out
    keep = np.argsort(np.hypot(actors.x, actors.y), kind="stable")[:rows]
    cols = [np.ones(n), actors.ids, actors.kind, actors.x, actors.y, actors.height / 2, actors.length, actors.width,
            actors.height, actors.yaw, actors.vx, actors.vy]
    out[:len(keep)] = np.stack([np.asarray(c, np.float64)[keep] for c in cols], axis=1)
    return out


def rule_changed_action(policy_native: np.ndarray, final_native: np.ndarray) -> bool:
    return not np.allclose(np.asarray(policy_native, np.float32), np.asarray(final_native, np.float32), atol=1e-6)


class BevOnlySensors:
    """Sensors of a `sensors=False` run: the cheap ego sensors (IMU, GNSS, speedometer) and an empty LiDAR
    sweep, so a stored frame still holds every field the schema requires while camera rendering and LiDAR
    ray casting are skipped (fast privileged-only data for teacher training)."""

    def __init__(self, schema_config: FrameSchemaConfig, seed: int):
        self.ego = EgoSensors(seed=np.random.SeedSequence(seed).spawn(3)[2])  # SensorSuite's ego stream
        self.max_points = schema_config.lidar_max_points

    def read(self, scene, prev_action) -> dict[str, np.ndarray]:
        out = self.ego.read(scene)
        out["lidar.points"] = np.zeros((self.max_points, 5), np.float32)
        out["lidar.num_points"] = np.int32(0)
        return out


class EpisodeRunner:
    """Drives one episode at a time in one simulator process; owns the BEV rasteriser and sensors."""

    def __init__(self, cfg: CollectConfig, policy: Policy, expert: Policy | None = None):
        self.cfg = cfg
        self.schema = FrameSchema(cfg.schema)
        self.policy = policy
        self.expert = expert
        self.rule = None
        if cfg.use_rule:
            self.rule = SafetyRule()
        self.rasterizer = BevRasterizer(self.schema.layout)
        self.needs_sensors = bool(getattr(policy, "needs_sensors", not policy.privileged))
        self.tap_fields = [n for n in self.schema.names if n.startswith("teacher.") and n.split(".", 1)[1] in cfg.schema.taps]

    def run(self, plan: EpisodePlan, sink: FrameSink, worker: int = 0,
            on_frame: Callable[[], None] | None = None) -> EpisodeOutcome:

        cfg = self.cfg
        sim = make_scenario(plan.scenario, plan.seed)
        try:
            scene = sim.reset(plan.seed)
            history = BevHistory(self.schema.layout)
            sensors = SensorSuite(cfg.schema, seed=plan.seed) if cfg.sensors else BevOnlySensors(cfg.schema, plan.seed)
            rng = np.random.default_rng([plan.seed, plan.repeat, 7])
            noisy = cfg.noise_std > 0 and rng.random() < cfg.noise_episode_fraction
            self.policy.reset(plan.seed)
            if self.expert is not None:
                self.expert.reset(plan.seed)
            sink.begin_episode(EpisodeMeta(plan.episode_id, plan.scenario, plan.seed, self.policy.name, worker,
                                           start_unix_ns=time.time_ns()))
            prev_triple = np.zeros(3, np.float32)
            max_steps = cfg.max_steps if cfg.max_steps is not None else sim.config.max_steps
            dt_ns = int(round(1e9 / sim.policy_hz))
            step = 0
            collision_step, last_moving_step = -1, 0
            fired_steps = 0
            # per-step decay of correlated noise (0: independent draws)
            keep = float(np.exp(-1.0 / (sim.policy_hz * cfg.noise_correlation_s))) if cfg.noise_correlation_s > 0 else 0.0
            noise = np.zeros(2, np.float32)
            while True:
                history.push(scene)
                store = step % cfg.store_every == 0
                obs = self._observe(scene, history, sensors, prev_triple, need_sensors=store or self.needs_sensors)
                out = self.policy.act(obs if self.policy.privileged else sensor_only(obs))
                policy_native = np.clip(np.asarray(out.native, np.float32), -1, 1)
                if cfg.use_rule:
                    final_native, fired, rule_id = self.rule.apply(scene, policy_native)
                else:
                    final_native, fired, rule_id = policy_native, False, 0
                final_native = np.asarray(final_native, np.float32)
                fired_steps += bool(fired) and rule_changed_action(policy_native, final_native)
                if noisy:
                    draw = rng.normal(0, cfg.noise_std, 2)
                    noise = (draw if keep == 0.0 else keep * noise + np.sqrt(1.0 - keep * keep) * draw).astype(np.float32)
                # a DAgger learner's action, when the policy drives with one (the labels stay the policy's own)
                driven = final_native if out.applied_native is None else np.asarray(out.applied_native, np.float32)
                applied = np.clip(driven + noise, -1, 1)
                if store:
                    expert_triple = None
                    if cfg.label_with_expert and self.expert is not None:
                        expert_triple = native_to_triple(self.expert.act(obs).native)
                    frame = self._frame(plan, step, step * dt_ns, scene, obs, out, policy_native, final_native,
                                        noise, bool(fired), int(rule_id), expert_triple)
                    sink.write_frame(frame)
                    if on_frame is not None:
                        on_frame()
                scene = sim.step(applied)
                prev_triple = native_to_triple(applied)
                step += 1
                if scene.collision and collision_step < 0:
                    collision_step = step
                if abs(scene.ego.speed) > 0.5:
                    last_moving_step = step
                if scene.done or step >= max_steps:
                    break
            outcome = sim.outcome if scene.done else "timeout"
            result = EpisodeOutcome(outcome=outcome, route_completion=float(scene.route_completion), num_steps=step,
                                    collision_step=collision_step, last_moving_step=last_moving_step,
                                    extras={"noisy": bool(noisy), "rule_fired_frac": fired_steps / max(1, step),
                                            "collided_with": str(scene.extras.get("collided_with", "vehicle")),
                                            # a policy's own per-episode figures (e.g. a probe's scores)
                                            **(self.policy.episode_extras() if hasattr(self.policy, "episode_extras")
                                               else {})})
            sink.end_episode(result)
            return result
        except BaseException:
            try:
                sink.abort_episode()
            except Exception:
                pass
            raise
        finally:
            sim.close()

    def _observe(self, scene, history, sensors, prev_triple, need_sensors: bool) -> Observation:
        bev = self.rasterizer.rasterize(scene, history)

        meas = roach_measurements(prev_triple, scene)
        sens = sensors.read(scene, prev_triple) if (sensors is not None and need_sensors) else {}
        sens["route.waypoints"] = route_waypoints(scene.route)
        return Observation(measurements=meas, command=int(scene.command),
                           target_point=np.asarray(scene.target_point, np.float32), bev=bev, scene=scene, sensors=sens)

    def _frame(self, plan, step, t_ns, scene, obs: Observation, out: PolicyOutput, policy_native, final_native,
               noise, fired, rule_id, expert_triple) -> dict:
        teacher_triple = native_to_triple(policy_native)
        final_triple = native_to_triple(final_native)
        zeros2 = np.zeros(2, np.float32)
        frame = {
            "episode_id": plan.episode_id, "step": np.int64(step), "t_ns": np.int64(t_ns), "seed": np.int64(plan.seed),
            **{k: v for k, v in obs.sensors.items() if k in self.schema},
            "measurements": obs.measurements.astype(np.float32),
            "ego.pose": scene.ego.pose, "ego.velocity": np.array([scene.ego.vx, scene.ego.vy], np.float32),
            "command": np.int8(obs.command), "target_point": obs.target_point,
            "route.completion": np.float32(scene.route_completion),
            "bev.masks": obs.bev,
            "teacher.alpha": np.asarray(out.alpha if out.alpha is not None else zeros2, np.float32),
            "teacher.beta": np.asarray(out.beta if out.beta is not None else zeros2, np.float32),
            "teacher.value": np.float32(out.value if out.value is not None else 0.0),
            "action.teacher": teacher_triple, "action.teacher_native": policy_native,
            "action.final": final_triple, "action.final_native": final_native,
            "action.expert": expert_triple if expert_triple is not None else np.zeros(3, np.float32),
            "action.has_expert": np.bool_(expert_triple is not None),
            "action.noise": noise,
            "rule_override": np.bool_(fired and rule_changed_action(policy_native, final_native)),
            "rule_id": np.int8(rule_id if fired else 0),
            "only_ap_brake": np.bool_(fired and teacher_triple[2] <= 0),
            "event.collision": np.bool_(scene.collision), "event.off_road": np.bool_(scene.off_road),
        }
        if "objects" in self.schema:
            frame["objects"] = objects_table(scene.actors, self.schema["objects"].shape[0])
        for name in self.tap_fields:
            tap = name.split(".", 1)[1]
            if tap not in out.taps:
                raise DrivekitError(f"policy {self.policy.name!r} gives no tap {tap!r}; collect with a teacher "
                                    "checkpoint, or with --no-features for expert data")
            frame[name] = np.asarray(out.taps[tap], np.float32)
        return frame
