"""LiDAR -> BEV feature: sweeps [-1, 0] stacked in the current ego frame with a time channel, pillar features.

As in the paper's SECOND input ("stack all point clouds and add an additional channel to indicate the
time-step"), but pillar-style (PointPillars) to stay cheap on a CPU:

    point p = (x, y, z, intensity) of sweep t in {-1, 0}, the history sweep moved into the current frame
    f(p)    = ReLU(W [dx / res, dy / res, z / 4, intensity, t])      dx, dy: offset from its cell centre
    pillar  = max over the points of the cell of f(p)                  (torch scatter_reduce "amax")
    occ_t   = log(1 + number of points of sweep t in the cell)
    BEV     = CNN([pillar; occ_-1; occ_0])
"""
from __future__ import annotations

import torch
import torch.nn as nn

from .camera import conv_bn_relu
from .geometry import BevGrid, rotate


class PillarLidarEncoder(nn.Module):
    def __init__(self, grid: BevGrid, channels: int = 32, sweeps: int = 2):
        super().__init__()
        self.grid = grid
        self.sweeps = sweeps
        self.point_net = nn.Sequential(nn.Linear(5, channels), nn.ReLU())
        self.bev_net = nn.Sequential(conv_bn_relu(channels + sweeps, channels), conv_bn_relu(channels, channels))
        self.out_channels = channels

    def scatter(self, points: torch.Tensor, num_points: torch.Tensor, prev_pose: torch.Tensor | None):
        """points (B, T, N, 5) oldest first, num_points (B, T), prev_pose (B, 3) -> (B, C + T, rows, cols)."""
        b, t, n, _ = points.shape
        xyz = points[..., :3].float()
        if t > 1:
            if prev_pose is None:
                raise ValueError("LiDAR history needs the previous ego pose in the current frame")
            # only the [-1, 0] pair has a pose; older sweeps would need their own
            moved = rotate(xyz[:, 0, :, :2], prev_pose[:, None, 2]) + prev_pose[:, None, :2]
            xyz = torch.cat([torch.cat([moved, xyz[:, 0, :, 2:]], -1)[:, None], xyz[:, 1:]], 1)
        valid = torch.arange(n, device=points.device).view(1, 1, n) < num_points.view(b, t, 1)
        cell = self.grid.cell_index(xyz[..., 0], xyz[..., 1])
        valid &= cell >= 0
        cells = self.grid.rows * self.grid.cols
        centres = self.grid.cell_centres.to(points.device).view(-1, 2)[cell.clamp(min=0)]
        time = torch.arange(-(t - 1), 1, device=points.device, dtype=torch.float32).view(1, t, 1, 1).expand(b, t, n, 1)
        feats = torch.cat([(xyz[..., :2] - centres) / self.grid.res_m, xyz[..., 2:3] / 4.0,
                           points[..., 3:4].float(), time], -1)
        f = self.point_net(feats)  # (B, T, N, C)
        c = f.shape[-1]
        # every invalid point goes to one spare cell per frame, dropped afterwards
        slot = torch.where(valid, cell, torch.full_like(cell, cells))
        slot = slot + torch.arange(b, device=points.device).view(b, 1, 1) * (cells + 1)
        pillars = torch.zeros(b * (cells + 1), c, device=points.device, dtype=f.dtype)
        pillars = pillars.scatter_reduce(0, slot.reshape(-1, 1).expand(-1, c), f.reshape(-1, c), "amax",
                                         include_self=True)  # ReLU features are >= 0: zero start is neutral
        pillars = pillars.view(b, cells + 1, c)[:, :cells]
        counts = torch.zeros(b * (cells + 1) * t, device=points.device)
        slot_t = slot * t + torch.arange(t, device=points.device).view(1, t, 1)
        counts.index_add_(0, slot_t.reshape(-1), valid.reshape(-1).float())
        counts = counts.view(b, cells + 1, t)[:, :cells]
        bev = torch.cat([pillars, torch.log1p(counts)], -1)  # (B, cells, C + T)
        return bev.permute(0, 2, 1).reshape(b, c + t, self.grid.rows, self.grid.cols)

    def forward(self, points: torch.Tensor, num_points: torch.Tensor, prev_pose: torch.Tensor | None = None):
        t = points.shape[1]
        bev = self.scatter(points, num_points, prev_pose)
        if t < self.sweeps:  # no history: zero occupancy channels for the missing sweeps
            pad = bev.new_zeros(bev.shape[0], self.sweeps - t, *bev.shape[2:])
            bev = torch.cat([bev[:, :-t], pad, bev[:, -t:]], 1)
        return self.bev_net(bev)
