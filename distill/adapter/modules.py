"""Adapter building blocks (docs/reference.md#driveadapter-adapters, paper Sec. 3.2 and supplement).

Adapter2d after teacher conv i (a ResNet bottleneck with squeeze-excitation), C = C_teacher + C_raw:
    x = [H_i; F_i]
    y = BN(Conv3x3_{C/4 -> C}(ReLU(BN(Conv3x3_{C -> C/4}(x)))))
    s = sigmoid(Conv1x1(ReLU(Conv1x1(0.5 avgpool(y) + 0.5 maxpool(y)))))
    H_i^Adpt = ReLU(Conv1x1_{C -> C_teacher}(ReLU(s * y + x)))           same shape as H_i

Adapter1d after the latent / policy_head (two-layer MLP):
    H^Adpt = ReLU(W_2 ReLU(W_1 [H; P(flatten(F_5))]))                  W_1: in -> 2 in, W_2: 2 in -> 256

RawFeaturePyramid: F (cropped to the teacher window) with the route mask appended, through convs with the
teacher's kernels and strides (BN + ReLU), gives F_i at the resolution of every H_i; P projects flatten(F_5).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from schemas.taps import ROACH_CONVS


class SqueezeExcitation(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.fc1 = nn.Conv2d(channels, channels, 1)
        self.fc2 = nn.Conv2d(channels, channels, 1)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        pooled = 0.5 * y.mean((2, 3), keepdim=True) + 0.5 * y.amax((2, 3), keepdim=True)
        return y * torch.sigmoid(self.fc2(torch.relu(self.fc1(pooled))))


class Adapter2d(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, identity_init: bool = False):
        super().__init__()
        mid = max(1, in_channels // 4)
        self.conv1 = nn.Conv2d(in_channels, mid, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(mid)
        self.conv2 = nn.Conv2d(mid, in_channels, 3, padding=1)
        self.bn2 = nn.BatchNorm2d(in_channels)
        self.se = SqueezeExcitation(in_channels)
        self.out_conv = nn.Conv2d(in_channels, out_channels, 1)
        if identity_init:
            self.set_identity()

    @torch.no_grad()
    def set_identity(self) -> None:
        """H_i -> H_i: the residual branch gives 0 (its last BN's scale and shift), the projection keeps the first
        out_channels inputs (H_i, post-ReLU, so the closing ReLU passes it unchanged)."""
        self.bn2.weight.zero_()
        self.bn2.bias.zero_()
        self.out_conv.weight.zero_()
        self.out_conv.weight[:, :, 0, 0] = torch.eye(self.out_conv.out_channels, self.out_conv.in_channels)
        self.out_conv.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv2(torch.relu(self.bn1(self.conv1(x)))))
        y = torch.relu(self.se(y) + x)
        return torch.relu(self.out_conv(y))


class Adapter1d(nn.Module):
    def __init__(self, in_dim: int, out_dim: int = 256, identity_init: bool = False):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, 2 * in_dim)
        self.fc2 = nn.Linear(2 * in_dim, out_dim)
        if identity_init:
            self.set_identity()

    @torch.no_grad()
    def set_identity(self) -> None:
        """H -> H: the first out_dim hidden units copy H (post-ReLU), the output reads only them; the other units
        keep their weights and start to count once fc2's zero columns learn."""
        out_dim, in_dim = self.fc2.out_features, self.fc1.in_features
        self.fc1.weight[:out_dim] = torch.eye(out_dim, in_dim)
        self.fc1.bias[:out_dim] = 0
        self.fc2.weight.zero_()
        self.fc2.weight[:, :out_dim] = torch.eye(out_dim)
        self.fc2.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.fc2(torch.relu(self.fc1(x))))


class RawFeaturePyramid(nn.Module):
    def __init__(self, in_channels: int, channels: tuple[int, ...], flat_dim: int, proj_dim: int = 1024):
        super().__init__()
        stages, c = [], in_channels
        for spec, out in zip(ROACH_CONVS, channels):
            stages.append(nn.Sequential(nn.Conv2d(c, out, spec.kernel, spec.stride), nn.BatchNorm2d(out), nn.ReLU()))
            c = out
        self.stages = nn.ModuleList(stages)
        self.channels = tuple(channels)
        self.project = nn.Linear(flat_dim, proj_dim)
        self.proj_dim = proj_dim

    def forward(self, raw: torch.Tensor, route_mask: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """raw (B, C, S, S), route (B, S, S) in [0, 1] or 0/255 -> [F_0..F_5], P(flatten(F_5)) (B, proj_dim)."""
        route = route_mask.float() / 255.0 if route_mask.dtype == torch.uint8 else route_mask.float()
        x = torch.cat([raw, route[:, None]], 1)
        out = []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out, self.project(x.flatten(1))
