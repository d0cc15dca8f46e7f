"""StudentBEV: sensors -> BEV segmentation of the teacher's classes + the raw BEV feature F.

    prev_pose = odometry(ego.velocity, imu.gyro, t_ns)                    previous ego frame in the current one
    L   = PillarLiDAR(sweeps [-1, 0] stacked in the current frame, time channel)
    C_t = Lift(cameras at t, stored calibration),  C = Conv([C_0; warp(C_-1, prev_pose)])   (paper supplement)
    F   = Conv([L; C])                                                 fused, on the student grid (res_m / cell)
    F   = upsample(crop(F, teacher window), teacher px)                the teacher's 192 x 192 window
    seg = upsample(SegHead(crop(F)))                                   logits of layout.seg_classes()

The route is drawn, not predicted: it is not a class (the DriveAdapter model takes the route mask separately).
The student reads only sensor fields of the frame schema: the constructor refuses any privileged FieldSpec.
Inputs are a dict keyed by frame field name, each (B, T, *field shape) with T = 2 frames [-1, 0] (or T = 1).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from datatools.bev.segmentation import from_segmentation
from schemas.bev import BevLayout
from schemas.errors import SchemaError
from schemas.frame import FrameSchema

from ..config import StudentConfig
from .camera import build_camera_lift, conv_bn_relu
from .geometry import BevGrid, previous_pose_from_odometry, warp_bev
from .lidar import PillarLidarEncoder

ODOMETRY_FIELDS = ("ego.velocity", "imu.gyro", "t_ns")


def student_fields(schema: FrameSchema, use_lidar: bool = True, use_cameras: bool = True) -> list[str]:
    """Frame fields the student reads; raises if any is privileged (ground truth a sensor agent may not see)."""
    names = list(ODOMETRY_FIELDS)
    if use_lidar:
        names += ["lidar.points", "lidar.num_points"]
    if use_cameras:
        for cam in schema.config.cameras:
            names += [f"camera.{cam.name}.{k}" for k in ("image", "intrinsics", "extrinsics", "distortion")]
    check_sensor_only(schema, names)
    return names


def check_sensor_only(schema: FrameSchema, names: list[str]) -> None:
    privileged = [n for n in names if schema[n].privileged]
    if privileged:
        raise SchemaError(f"the student may read sensor fields only; privileged: {', '.join(privileged)}")


class StudentBEV(nn.Module):
    def __init__(self, config: StudentConfig, schema: FrameSchema):
        super().__init__()
        self.config = config
        self.schema = schema
        self.layout: BevLayout = schema.layout
        self.fields = student_fields(schema, config.use_lidar, config.use_cameras)
        self.cameras = [c.name for c in schema.config.cameras] if config.use_cameras else []
        self.grid = BevGrid.for_layout(self.layout, config.bev_res_m, config.margin_m)
        self.margin_cells = round(config.margin_m / config.bev_res_m)
        self.num_classes = len(self.layout.seg_classes())
        fused_in = 0
        self.lidar = None
        if config.use_lidar:
            self.lidar = PillarLidarEncoder(self.grid, config.lidar_channels, sweeps=2 if config.history else 1)
            fused_in += self.lidar.out_channels
        self.camera_lift = None
        if self.cameras:
            self.camera_lift = build_camera_lift(config.camera_lift, self.grid, config.camera_channels,
                                                 config.image_stride, config.ipm_heights_m,
                                                 config.lss_depth_bins, config.lss_depth_m)
            lifted = self.camera_lift.out_channels * (2 if config.history else 1)
            self.camera_fuse = conv_bn_relu(lifted, config.camera_channels)
            fused_in += config.camera_channels
        self.fuse = nn.Sequential(conv_bn_relu(fused_in, config.raw_channels),
                                  conv_bn_relu(config.raw_channels, config.raw_channels))
        self.seg_head = nn.Sequential(conv_bn_relu(config.raw_channels, config.raw_channels),
                                      nn.Conv2d(config.raw_channels, self.num_classes, 1))

    @property
    def raw_channels(self) -> int:
        return self.config.raw_channels

    def history_request(self) -> dict[str, list[int]]:
        """Frame offsets per field for a history-window reader (datatools.read.DriveDataset `history=`):
        [-1, 0] for what changes between frames; calibration is read from the current frame only."""
        if not self.config.history:
            return {}
        static = (".intrinsics", ".extrinsics", ".distortion")
        return {n: [-1, 0] for n in self.fields if not n.endswith(static)}

    # ------------------------------------------------------------------ inputs
    def _get(self, inputs: dict, name: str) -> torch.Tensor:
        """(B, T, *shape) of a sensor field; a field given without the time axis counts as T = 1."""
        if name not in self.fields:
            raise SchemaError(f"student asked for field {name!r}, which it does not declare")
        if name not in inputs:
            raise SchemaError(f"student input is missing field {name!r}")
        x = torch.as_tensor(inputs[name])
        spec = self.schema[name]
        if x.ndim == 1 + len(spec.shape):
            x = x.unsqueeze(1)
        if tuple(x.shape[2:]) != tuple(spec.shape):
            raise SchemaError(f"student input {name!r} has shape {tuple(x.shape)}, expected (B, T, "
                              f"{', '.join(map(str, spec.shape))})")
        return x

    def previous_pose(self, inputs: dict) -> torch.Tensor | None:
        t_ns = self._get(inputs, "t_ns")
        if t_ns.shape[1] < 2:
            return None
        dt = (t_ns[:, -1] - t_ns[:, -2]).float() * 1e-9
        velocity = self._get(inputs, "ego.velocity")[:, -2:].float()
        yaw_rate = self._get(inputs, "imu.gyro")[:, -2:, 2].float()
        return previous_pose_from_odometry(velocity, yaw_rate, dt)

    # ------------------------------------------------------------------ forward
    def forward(self, inputs: dict) -> dict[str, torch.Tensor]:
        prev_pose = self.previous_pose(inputs) if self.config.history else None
        parts = []
        if self.lidar is not None:
            pts, num = self._get(inputs, "lidar.points"), self._get(inputs, "lidar.num_points")
            keep = 2 if prev_pose is not None else 1
            pts, num = pts[:, -keep:], num[:, -keep:]
            parts.append(self.lidar(pts, num, prev_pose))
        if self.camera_lift is not None:
            parts.append(self.camera_feature(inputs, prev_pose))
        f = self.fuse(torch.cat(parts, 1))
        m = self.margin_cells
        if m:
            f = f[:, :, m:-m, m:-m]
        size = (self.layout.size_px, self.layout.size_px)
        seg = self.seg_head(f)
        return {
            "seg_logits": F.interpolate(seg, size=size, mode="bilinear", align_corners=False),
            "raw_feature": F.interpolate(f, size=size, mode="bilinear", align_corners=False),
        }

    def camera_feature(self, inputs: dict, prev_pose: torch.Tensor | None) -> torch.Tensor:
        images = torch.stack([self._get(inputs, f"camera.{c}.image") for c in self.cameras], 2)  # (B, T, N, H, W, 3)
        calib = {k: torch.stack([self._get(inputs, f"camera.{c}.{k}")[:, -1] for c in self.cameras], 1)
                 for k in ("intrinsics", "extrinsics", "distortion")}
        cur = self.camera_lift(images[:, -1], calib)
        if not self.config.history:
            return self.camera_fuse(cur)
        if prev_pose is None or images.shape[1] < 2:
            hist = torch.zeros_like(cur)
        else:
            # a fixed mount: the current calibration holds for the previous frame too
            hist = warp_bev(self.camera_lift(images[:, -2], calib), prev_pose, self.grid)
        return self.camera_fuse(torch.cat([cur, hist], 1))


# ---------------------------------------------------------------------------------------------- BEV for the teacher
def seg_to_teacher_bev(seg_logits: torch.Tensor, route_mask: torch.Tensor, layout: BevLayout,
                       straight_through: bool = True) -> torch.Tensor:
    """Predicted classes -> the teacher's input in [0, 1], hard (thresholded, merged back to mixed values) in
    the forward pass with the soft expected value's gradient (straight-through, as DriveAdapter does).

    The soft merge only carries the gradient: where none can flow back (no autograd, logits that need no
    gradient, or straight_through=False because the caller detaches the result) the hard masks are returned
    alone, exactly (hard + soft - soft would differ from them by float rounding) and at half the cost."""
    p = seg_logits.sigmoid()
    hard = from_segmentation(p.detach(), route_mask, layout, mode="hard").float() / 255.0
    if not (straight_through and torch.is_grad_enabled() and seg_logits.requires_grad):
        return hard
    soft = from_segmentation(p, route_mask, layout, mode="soft") / 255.0
    return hard + soft - soft.detach()


def collate_windows(windows: list[list[dict]], names: list[str]) -> dict[str, torch.Tensor]:
    """B history windows of T frames (dicts keyed by field name, oldest first) -> {name: (B, T, ...)} tensors."""
    import numpy as np

    out = {}
    for n in names:
        try:
            out[n] = torch.from_numpy(np.stack([np.stack([np.asarray(f[n]) for f in w]) for w in windows]))
        except KeyError:
            raise SchemaError(f"a frame of the window lacks field {n!r}") from None
    return out
