"""Vehicle and action classes that the drivekit environments plug into highway-env.

- ``EgoVehicle``: highway-env's kinematic bicycle, but braking stops the car instead of driving it
  backwards (highway-env integrates the speed freely below zero).
- ``EgoContinuousAction``: highway-env's ContinuousAction creating an ``EgoVehicle``.
- ``HighwayIDMVehicle`` / ``JunctionIDMVehicle``: the IDM traffic of each family as its own class
  (and, like the ego, never driving backwards).
  IntersectionEnv writes IDM constants onto the class named in ``other_vehicles_type`` for the whole
  process; giving each family its own subclass, with the library defaults pinned on the highway one,
  keeps families independent inside one process.
"""
from __future__ import annotations

import numpy as np

from highway_env.envs.common.action import ContinuousAction
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle


class EgoVehicle(Vehicle):
    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:
            # the position update of this step used the speed before braking, so clamping here is exact
            self.speed = 0.0

    def predict_trajectory_constant_speed(self, times: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        """The same Euler rollout as highway-env's (constant speed and steering), without deep-copying the
        vehicle; the copy drags the whole road along and dominated the intersection's traffic regulation."""
        steering = float(self.action["steering"]) if self.prediction_type == "constant_steering" else 0.0
        beta = np.arctan(1 / 2 * np.tan(steering))
        position, heading, speed = self.position.copy(), float(self.heading), float(self.speed)
        positions, headings = [], []
        for dt in np.diff(np.concatenate(([0.0], times))):
            position = position + speed * np.array([np.cos(heading + beta), np.sin(heading + beta)]) * dt
            heading += speed * np.sin(beta) / (self.LENGTH / 2) * dt
            positions.append(position.copy())
            headings.append(heading)
        return positions, headings


class EgoContinuousAction(ContinuousAction):
    @property
    def vehicle_class(self):
        return EgoVehicle


class _NoReverseIDM(IDMVehicle):
    """IDM with target speed 0 (yielding at a junction) integrates its speed below zero and backs into
    whoever waits behind it; a stopped car stays stopped."""

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0


class HighwayIDMVehicle(_NoReverseIDM):
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0
    DISTANCE_WANTED = 5.0 + ControlledVehicle.LENGTH


class JunctionIDMVehicle(_NoReverseIDM):
    """Constants set by IntersectionEnv on every reset (jam distance 7 m, comfort accel 6 / -3)."""


def class_path(cls) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"
