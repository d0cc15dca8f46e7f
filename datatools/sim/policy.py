"""The Policy protocol: anything that drives. The rule-based expert is one, a teacher checkpoint another.

It sits in sim/, below both the expert (sim/expert.py) and the collector (collect/), which import it downward.
datatools never imports distill; distill/agents.py turns a checkpoint into a Policy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from datatools.sim.state import SceneState
from schemas import FrameSchema


@dataclass
class Observation:
    measurements: np.ndarray  # (6,) Roach measurements (schemas FieldSpec "measurements")
    command: int
    target_point: np.ndarray  # (2,) ego frame
    bev: np.ndarray | None = None  # (C, H, W) uint8 privileged BEV, None for sensor-only agents
    scene: SceneState | None = None  # privileged full state, None for sensor-only agents
    sensors: dict[str, np.ndarray] = field(default_factory=dict)  # frame fields: camera.*, lidar.*, imu.*, ...


@dataclass
class PolicyOutput:
    native: np.ndarray  # (2,) accel, steer in [-1, 1] (steer positive = left)
    alpha: np.ndarray | None = None  # (2,) Beta parameters when the policy has them
    beta: np.ndarray | None = None
    value: float | None = None
    taps: dict[str, np.ndarray] = field(default_factory=dict)  # named feature taps (schemas.ALL_TAPS)
    # the action the simulator applies instead of the rule-checked `native` (a DAgger mixture: the learner drives
    # while the output, and so every label the collector stores, stays the labelling policy's); None: `native`
    applied_native: np.ndarray | None = None


@runtime_checkable
class Policy(Protocol):
    name: str
    privileged: bool  # True: needs obs.bev / obs.scene; False: sensors only
    # optional attribute `needs_sensors` (default: not privileged): the collector renders cameras / LiDAR at
    # every step for such a policy, not only on stored frames

    def reset(self, seed: int) -> None: ...

    def act(self, obs: Observation) -> PolicyOutput: ...


def sensor_only(obs: Observation) -> Observation:
    """The observation a sensor-only agent may see: no BEV, no scene state, no privileged sensor field."""

    privileged = {f.name for f in FrameSchema().fields.values() if f.privileged}
    sensors = {k: v for k, v in obs.sensors.items()
               if k not in privileged and not k.endswith((".depth", ".semantic"))}
    return Observation(measurements=obs.measurements, command=obs.command, target_point=obs.target_point,
                       bev=None, scene=None, sensors=sensors)
