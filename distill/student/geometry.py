"""Geometry of the student: its BEV grid, ego motion from odometry, BEV warping, camera sampling grids.

BEV convention (the same as datatools/bev): ego frame x forward, y left; a grid row runs from far ahead (row 0)
to behind, a column from left (col 0) to right; cell (r, c) covers [c, c+1) x [r, r+1) so its centre is at
    x = ahead - (r + 0.5) * res,     y = side - (c + 0.5) * res.
Cameras (FieldSpec camera.*.extrinsics): camera-to-ego 4x4, camera axes x right, y down, z forward;
intrinsics a pinhole K; distortion Brown-Conrady (k1, k2, p1, p2, k3), applied through OpenCV.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
import torch

from schemas.bev import BevLayout
from schemas.errors import SchemaError


@dataclass(frozen=True)
class BevGrid:
    """A metric BEV grid in the ego frame: the teacher's window at `res_m` per cell, grown by `margin_m`."""

    ahead_m: float
    behind_m: float
    side_m: float
    res_m: float

    @staticmethod
    def for_layout(layout: BevLayout, res_m: float, margin_m: float = 0.0) -> "BevGrid":
        e = layout.extent_m
        grid = BevGrid(e["ahead"] + margin_m, e["behind"] + margin_m, e["side"] + margin_m, res_m)
        for what, n in (("rows", (grid.ahead_m + grid.behind_m) / res_m), ("cols", 2 * grid.side_m / res_m),
                        ("margin cells", margin_m / res_m), ("teacher px per cell", res_m * layout.px_per_m)):
            if abs(n - round(n)) > 1e-6:
                raise SchemaError(f"student BEV grid at {res_m} m/cell, margin {margin_m} m: {what} is not a "
                                  f"whole number ({n:.3f}); pick a resolution that divides the teacher window")
        return grid

    @property
    def rows(self) -> int:
        return round((self.ahead_m + self.behind_m) / self.res_m)

    @property
    def cols(self) -> int:
        return round(2 * self.side_m / self.res_m)

    @cached_property
    def cell_centres(self) -> torch.Tensor:
        """(rows, cols, 2) ego x, y of every cell centre."""
        r = torch.arange(self.rows, dtype=torch.float32)
        c = torch.arange(self.cols, dtype=torch.float32)
        x = self.ahead_m - (r + 0.5) * self.res_m
        y = self.side_m - (c + 0.5) * self.res_m
        return torch.stack(torch.meshgrid(x, y, indexing="ij"), -1)

    def cell_index(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Flat cell index of ego points; -1 outside the grid."""
        r = torch.floor((self.ahead_m - x) / self.res_m).long()
        c = torch.floor((self.side_m - y) / self.res_m).long()
        inside = (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
        return torch.where(inside, r * self.cols + c, torch.full_like(r, -1))

    def normalized(self, xy: torch.Tensor) -> torch.Tensor:
        """Ego (..., 2) -> grid_sample coordinates (..., 2) in [-1, 1] (align_corners=False)."""
        gx = (self.side_m - xy[..., 1]) / self.side_m - 1.0
        gy = 2.0 * (self.ahead_m - xy[..., 0]) / (self.ahead_m + self.behind_m) - 1.0
        return torch.stack([gx, gy], -1)


# ---------------------------------------------------------------------------------------------- ego motion
def rotate(xy: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def previous_pose_from_odometry(velocity: torch.Tensor, yaw_rate: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """Pose (x, y, yaw) of the previous ego frame in the current one, from ego-frame velocity + gyro.

    velocity: (B, 2, 2) ego-frame (vx, vy) at [previous, current]; yaw_rate: (B, 2); dt: (B,) seconds.
    Midpoint dead reckoning: the ego turns by dyaw = mean(yaw_rate) dt and moves mean(|v|) dt along its slip
    direction beta = atan2(vy, vx) plus half the turn (the chord of a constant turn; the kinematic bicycle
    of highway-env moves at heading + beta, so beta matters in every turn). The student may not read
    ego.pose (privileged).
    """
    dyaw = 0.5 * (yaw_rate[:, 0] + yaw_rate[:, 1]) * dt
    dist = 0.5 * (velocity[:, 0].norm(dim=-1) + velocity[:, 1].norm(dim=-1)) * dt
    slip = torch.atan2(velocity[..., 1], velocity[..., 0]).mean(1)
    # the current ego in the previous frame ...
    cur_in_prev = torch.stack([dist * torch.cos(slip + dyaw / 2), dist * torch.sin(slip + dyaw / 2)], -1)
    # ... inverted: the previous ego in the current frame
    prev_in_cur = -rotate(cur_in_prev, -dyaw)
    return torch.cat([prev_in_cur, -dyaw[:, None]], -1)


def warp_bev(feature: torch.Tensor, prev_pose: torch.Tensor, grid: BevGrid) -> torch.Tensor:
    """Resample a BEV feature of the previous frame into the current ego frame.

    prev_pose (B, 3): the previous ego frame in the current one. A current cell centre p lies at
    p_prev = R(-yaw) (p - t) in the previous frame; cells that were outside the old grid come back zero.
    """
    centres = grid.cell_centres.to(feature.device)[None]  # (1, H, W, 2)
    t = prev_pose[:, None, None, :2]
    yaw = prev_pose[:, None, None, 2]
    p_prev = rotate(centres - t, -yaw)
    return torch.nn.functional.grid_sample(feature, grid.normalized(p_prev), mode="bilinear",
                                           padding_mode="zeros", align_corners=False)


# ---------------------------------------------------------------------------------------------- cameras
def project_to_image(points_ego: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray,
                     distortion: np.ndarray, image_hw: tuple[int, int], max_tan: float = 4.0):
    """Ego points (N, 3) -> pixel (u, v) (N, 2) with OpenCV's distortion model, and a (N,) visibility mask.

    Visibility is judged on the undistorted ray (in front of the camera, inside the image with a pixel of
    slack, and within `max_tan` of the axis) because the distortion polynomial folds far-off rays back into
    the image.
    """
    ego_to_cam = np.linalg.inv(extrinsics.astype(np.float64))
    pc = points_ego @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
    z = pc[:, 2]
    front = z > 0.1
    zs = np.where(front, z, 1.0)
    xn, yn = pc[:, 0] / zs, pc[:, 1] / zs
    k = intrinsics.astype(np.float64)
    u0, v0 = k[0, 0] * xn + k[0, 2], k[1, 1] * yn + k[1, 2]
    h, w = image_hw
    visible = front & (np.abs(xn) < max_tan) & (np.abs(yn) < max_tan) & \
        (u0 >= -1) & (u0 <= w) & (v0 >= -1) & (v0 <= h)
    rvec, _ = cv2.Rodrigues(ego_to_cam[:3, :3])
    uv, _ = cv2.projectPoints(points_ego.astype(np.float64), rvec, ego_to_cam[:3, 3], k,
                              distortion.astype(np.float64))
    uv = uv.reshape(-1, 2)
    visible &= (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    return uv, visible


def pixel_to_normalized(uv: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """OpenCV pixel coordinates (pixel centres at integers) -> grid_sample coordinates (align_corners=False)."""
    h, w = image_hw
    return np.stack([(2 * uv[..., 0] + 1) / w - 1, (2 * uv[..., 1] + 1) / h - 1], -1)


def undistorted_rays(uv: np.ndarray, intrinsics: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) -> unit-depth rays (N, 3) in camera axes (OpenCV undistortion)."""
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), intrinsics.astype(np.float64),
                             distortion.astype(np.float64)).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1))], 1)


def calibration_key(intrinsics: np.ndarray, extrinsics: np.ndarray, distortion: np.ndarray) -> bytes:
    return b"".join(np.ascontiguousarray(a, dtype=np.float32).tobytes() for a in (intrinsics, extrinsics, distortion))
