"""Sensors rendered from a SceneState: cameras, LiDAR, IMU / GNSS / speedometer, Roach measurements.

Defaults (chosen by bench/sensors.py against the 20 ms per frame budget on one core): four 160 x 96 cameras
(the schema's default), a 64-ring LiDAR at 1.8 deg horizontal resolution (200 azimuths: a highway sweep
stays under the schema's 8192-point budget without subsampling).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from schemas import FrameSchemaConfig
from datatools.sim.state import SceneState
from .cameras import Camera, CameraRig, camera_to_ego, default_cameras, render_cameras, undistort
from .imu import EgoSensorNoise, EgoSensors, gear, measurements
from .lidar import Lidar, LidarConfig, ego_motion, stack_sweeps

DEFAULT_LIDAR_RES_DEG = LidarConfig.horizontal_res_deg


class SensorSuite:
    """Every sensor field of a FrameSchema for one ego: camera.*, lidar.*, imu.*, gnss.position, speed,
    measurements. One seed drives all sensor noise; `reset(seed)` reseeds for a new episode."""

    def __init__(self, schema_config: FrameSchemaConfig | None = None, seed: int = 0, *,
                 lidar: LidarConfig | None = None, camera_noise_std: float = 2.0,
                 ego_noise: EgoSensorNoise | None = None):
        self.config = schema_config or FrameSchemaConfig()
        # the point budget is the schema's, whatever the LiDAR config says
        lidar = replace(lidar or LidarConfig(), max_points=self.config.lidar_max_points)
        self.cameras = CameraRig.from_schema_config(self.config, noise_std=camera_noise_std)
        self.lidar = Lidar(lidar)
        self.ego = EgoSensors(ego_noise)
        self.reset(seed)

    def reset(self, seed: int) -> None:
        children = np.random.SeedSequence(seed).spawn(3)
        self.cameras.reseed(children[0])
        self.lidar.reseed(children[1])
        self.ego.reseed(children[2])

    def read(self, scene: SceneState, prev_action) -> dict[str, np.ndarray]:
        """prev_action: the (throttle, steer, brake) applied at the previous step (zeros at the first)."""
        out = self.cameras.render(scene)
        out["lidar.points"], out["lidar.num_points"] = self.lidar.read(scene)
        out.update(self.ego.read(scene))
        out["measurements"] = measurements(prev_action, scene)
        return out


__all__ = ["SensorSuite", "Camera", "CameraRig", "camera_to_ego", "default_cameras", "render_cameras", "undistort",
           "EgoSensorNoise", "EgoSensors", "gear", "measurements", "Lidar", "LidarConfig", "ego_motion",
           "stack_sweeps", "DEFAULT_LIDAR_RES_DEG"]
