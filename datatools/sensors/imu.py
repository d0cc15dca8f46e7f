"""Ego-state sensors: IMU, GNSS, speedometer, and the Roach measurement vector.

highway-env moves the ego in the plane, so the IMU's specific force is (ax, ay, +g) in the ego frame
(an accelerometer at rest reads +g upwards) and its angular rate is (0, 0, yaw rate). Noise is Gaussian
with a configurable std and a seeded generator, so a seed reproduces a run.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.errors import DrivekitError
from datatools.sim.state import SceneState

GRAVITY = 9.81
# highway-env has no gearbox; an automatic one is emulated from speed so gear/5 carries the same meaning
# as Roach's measurement (reverse = 0, then gears 1..5 above each shift speed in m/s)
SHIFT_SPEEDS_MPS = (6.0, 11.0, 16.0, 22.0)


@dataclass(frozen=True)
class EgoSensorNoise:
    accel_std: float = 0.05  # m/s^2
    gyro_std: float = 0.002  # rad/s
    gnss_std: float = 0.5  # m, horizontal
    gnss_vertical_std: float = 1.0  # m
    speed_std: float = 0.0  # m/s

    def check(self) -> None:
        bad = {k: v for k, v in self.__dict__.items() if v < 0}
        if bad:
            raise DrivekitError(f"sensor noise std must be >= 0, got {bad}")


def gear(speed: float) -> int:
    if speed < -0.1:
        return 0
    return 1 + int(np.searchsorted(SHIFT_SPEEDS_MPS, speed, side="right"))


def measurements(prev_action_triple, scene: SceneState) -> np.ndarray:
    """Roach measurements (6,) float32: previous throttle, steer, brake, gear/5, ego-frame vx, vy."""
    a = np.asarray(prev_action_triple, np.float64).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise DrivekitError(f"previous action must be a finite (throttle, steer, brake) triple, got {a.tolist()}")
    return np.array([a[0], a[1], a[2], gear(scene.ego.speed) / 5.0, scene.ego.vx, scene.ego.vy], np.float32)


class EgoSensors:
    """IMU, GNSS and speedometer of one ego, with their own seeded noise."""

    def __init__(self, noise: EgoSensorNoise | None = None, seed: int = 0):
        self.noise = noise or EgoSensorNoise()
        self.noise.check()
        self.rng = np.random.default_rng(seed)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def imu(self, scene: SceneState) -> tuple[np.ndarray, np.ndarray]:
        e, n = scene.ego, self.noise
        accel = np.array([e.ax, e.ay, GRAVITY]) + self.rng.normal(0.0, n.accel_std, 3)
        gyro = np.array([0.0, 0.0, e.yaw_rate]) + self.rng.normal(0.0, n.gyro_std, 3)
        return accel.astype(np.float32), gyro.astype(np.float32)

    def gnss(self, scene: SceneState) -> np.ndarray:
        n = self.noise
        err = self.rng.normal(0.0, 1.0, 3) * [n.gnss_std, n.gnss_std, n.gnss_vertical_std]
        return np.array([scene.ego.x, scene.ego.y, 0.0]) + err

    def speed(self, scene: SceneState) -> np.float32:
        """Signed speed along the heading (negative when reversing)."""
        return np.float32(scene.ego.speed + self.rng.normal(0.0, self.noise.speed_std))

    def read(self, scene: SceneState) -> dict[str, np.ndarray]:
        accel, gyro = self.imu(scene)
        return {"imu.accel": accel, "imu.gyro": gyro, "gnss.position": self.gnss(scene), "speed": self.speed(scene)}
