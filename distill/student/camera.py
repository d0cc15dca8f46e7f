"""Cameras -> BEV feature, from the stored calibration (intrinsics, extrinsics, distortion per frame).

Two lifts, one interface ``lift(images (B, N, H, W, 3) uint8, calib) -> (B, C_out, rows, cols)``:

* ``IPMLift`` (default): every BEV cell centre, placed at a few fixed heights (ground plane and 1 m), is
  projected into every camera through OpenCV's distortion model once per calibration; the image features are
  read there by ``F.grid_sample`` and averaged over the cameras that see the cell; the heights become channels
  (inverse perspective mapping; Harley et al., "Simple-BEV", 2022, found such bilinear sampling as good as
  depth-based splatting).
* ``LiftSplat`` (Philion & Fidler 2020; what the paper uses via BEVDepth): every feature pixel predicts a
  softmax over depth bins; feature x depth probability is splatted into BEV cells with ``index_add_``.

Sampling grids / splat indices depend only on the calibration, so they are cached by its bytes.
Chosen by measurement (bench/bench_models.py, one CPU thread, 4 cameras 160 x 96, 32 channels, 96 x 96 grid):
IPM at two heights costs about the same forward as lift-splat with 24 bins (12.2 vs 11.4 ms/sample) but 0.70x
its forward + backward (29 vs 42 ms/sample, index_add's backward and the depth x feature outer product are the
price), gives twice the channels (one set per height) and needs no depth supervision (camera depth is
privileged). IPM is the default; lift-splat stays a switch (student.camera_lift: lss).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .geometry import (BevGrid, calibration_key, pixel_to_normalized, project_to_image, undistorted_rays)


def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class ImageEncoder(nn.Module):
    """A small CNN: RGB -> features at 1/stride resolution (stride 2, 4 or 8)."""

    def __init__(self, out_channels: int, stride: int = 4):
        super().__init__()
        if stride not in (2, 4, 8):
            raise ValueError(f"image stride must be 2, 4 or 8, got {stride}")
        layers, c = [], 3
        widths = [16, 32, 48][: int(np.log2(stride))]
        for w in widths:
            layers.append(conv_bn_relu(c, w, 3, 2))
            c = w
        layers.append(conv_bn_relu(c, out_channels, 3, 1))
        self.net = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1) * 255)
        self.register_buffer("inv_std", 1.0 / (torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1) * 255))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(M, H, W, 3) uint8 -> (M, C, H/stride, W/stride)."""
        x = images.permute(0, 3, 1, 2).float()
        return self.net((x - self.mean) * self.inv_std)


class _CalibratedLift(nn.Module):
    """Caches per-calibration geometry (numpy -> torch) for a batch of frames with N cameras each."""

    def __init__(self, grid: BevGrid):
        super().__init__()
        self.grid = grid
        self._cache: dict[bytes, torch.Tensor] = {}

    def _geometry(self, k: np.ndarray, e: np.ndarray, d: np.ndarray, image_hw) -> torch.Tensor:
        key = calibration_key(k, e, d) + bytes(str(image_hw), "ascii")
        if key not in self._cache:
            if len(self._cache) > 256:  # calibrations are few; a bound keeps a pathological stream in check
                self._cache.clear()
            self._cache[key] = self._build(k, e, d, image_hw)
        return self._cache[key]

    def batch_geometry(self, calib: dict, image_hw, device) -> torch.Tensor:
        """Stack per (frame, camera) geometry -> (B, N, ...)."""
        ks, es, ds = (calib[n].detach().cpu().numpy() for n in ("intrinsics", "extrinsics", "distortion"))
        b, n = ks.shape[:2]
        out = [[self._geometry(ks[i, j], es[i, j], ds[i, j], image_hw) for j in range(n)] for i in range(b)]
        return torch.stack([torch.stack(row) for row in out]).to(device)

    def _build(self, k, e, d, image_hw) -> torch.Tensor:
        raise NotImplementedError


class IPMLift(_CalibratedLift):
    def __init__(self, grid: BevGrid, channels: int, stride: int = 4, heights_m: tuple = (0.0, 1.0)):
        super().__init__(grid)
        self.heights = tuple(float(h) for h in heights_m)
        self.encoder = ImageEncoder(channels, stride)
        self.out_channels = channels * len(self.heights)

    def _build(self, k, e, d, image_hw) -> torch.Tensor:
        """(heights * rows, cols, 3): grid_sample x, y and a visibility flag per cell and height."""
        xy = self.grid.cell_centres.numpy().reshape(-1, 2)
        pts = np.concatenate([np.concatenate([xy, np.full((len(xy), 1), h)], 1) for h in self.heights])
        uv, visible = project_to_image(pts, k, e, d, image_hw)
        g = pixel_to_normalized(uv, image_hw)
        g = np.where(visible[:, None], g, 2.0)  # outside [-1, 1]: grid_sample returns zeros
        out = np.concatenate([g, visible[:, None].astype(np.float64)], 1)
        return torch.from_numpy(out.reshape(len(self.heights) * self.grid.rows, self.grid.cols, 3).astype(np.float32))

    def forward(self, images: torch.Tensor, calib: dict) -> torch.Tensor:
        b, n, h, w, _ = images.shape
        feat = self.encoder(images.reshape(b * n, h, w, 3))  # (B N, C, h', w')
        geo = self.batch_geometry(calib, (h, w), feat.device)  # (B, N, nh rows, cols, 3)
        sampled = F.grid_sample(feat, geo[..., :2].reshape(b * n, *geo.shape[2:4], 2), mode="bilinear",
                                padding_mode="zeros", align_corners=False)  # (B N, C, nh rows, cols)
        sampled = sampled.view(b, n, feat.shape[1], len(self.heights), self.grid.rows, self.grid.cols)
        # a cell a camera does not see was sampled at (2, 2), outside the image: it is already zero
        seen_by = geo[..., 2].view(b, n, 1, len(self.heights), self.grid.rows, self.grid.cols).sum(1)
        mean = sampled.sum(1) / seen_by.clamp(min=1.0)  # average over the cameras that see a cell
        return mean.flatten(1, 2)  # (B, C * heights, rows, cols)


class LiftSplat(_CalibratedLift):
    def __init__(self, grid: BevGrid, channels: int, stride: int = 4, depth_bins: int = 24,
                 depth_m: tuple = (2.0, 40.0)):
        super().__init__(grid)
        self.stride = stride
        self.channels = channels
        self.depths = np.linspace(depth_m[0], depth_m[1], depth_bins)
        self.encoder = ImageEncoder(channels, stride)
        self.depth_and_feature = nn.Conv2d(channels, depth_bins + channels, 1)
        self.out_channels = channels

    def _build(self, k, e, d, image_hw) -> torch.Tensor:
        """(D, h', w') flat BEV cell index of every (depth bin, feature pixel); -1 outside the grid."""
        h, w = image_hw
        hs, ws = h // self.stride, w // self.stride
        jj, ii = np.meshgrid(np.arange(ws), np.arange(hs))
        # centre of each feature pixel in image pixel coordinates
        uv = np.stack([(jj + 0.5) * (w / ws) - 0.5, (ii + 0.5) * (h / hs) - 0.5], -1).reshape(-1, 2)
        rays = undistorted_rays(uv, k, d)  # (P, 3) camera axes, z = 1
        pts_cam = rays[None] * self.depths[:, None, None]  # (D, P, 3)
        pts_ego = pts_cam @ e[:3, :3].T.astype(np.float64) + e[:3, 3]
        idx = self.grid.cell_index(torch.from_numpy(pts_ego[..., 0]).float(), torch.from_numpy(pts_ego[..., 1]).float())
        return idx.view(len(self.depths), hs, ws)

    def forward(self, images: torch.Tensor, calib: dict) -> torch.Tensor:
        b, n, h, w, _ = images.shape
        out = self.depth_and_feature(self.encoder(images.reshape(b * n, h, w, 3)))
        d = len(self.depths)
        depth = out[:, :d].softmax(1)  # (B N, D, h', w')
        feat = out[:, d:]  # (B N, C, h', w')
        frustum = depth[:, :, None] * feat[:, None]  # (B N, D, C, h', w')
        idx = self.batch_geometry(calib, (h, w), out.device)  # (B, N, D, h', w')
        cells = self.grid.rows * self.grid.cols
        # one spare cell per frame takes every point outside the grid
        flat = torch.where(idx >= 0, idx, torch.full_like(idx, cells))
        flat = flat + torch.arange(b, device=idx.device).view(b, 1, 1, 1, 1) * (cells + 1)
        values = frustum.view(b, n, d, self.channels, *feat.shape[2:]).permute(0, 1, 2, 4, 5, 3)
        bev = torch.zeros(b * (cells + 1), self.channels, device=out.device, dtype=values.dtype)
        bev.index_add_(0, flat.reshape(-1), values.reshape(-1, self.channels))
        bev = bev.view(b, cells + 1, self.channels)[:, :cells]
        return bev.permute(0, 2, 1).reshape(b, self.channels, self.grid.rows, self.grid.cols)


def build_camera_lift(kind: str, grid: BevGrid, channels: int, stride: int, heights_m, depth_bins, depth_m):
    if kind == "ipm":
        return IPMLift(grid, channels, stride, heights_m)
    return LiftSplat(grid, channels, stride, depth_bins, depth_m)
