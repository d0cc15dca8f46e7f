"""RoachNet: the Roach teacher network (docs/reference.md#roach-teacher-network), its feature taps returned explicitly.

    H_0 = bev / 255                                    (C, 192, 192), C from the BEV layout
    H_i = ReLU(Conv_i(H_{i-1})),  i = 1..6             taps cnn0..cnn5 (no padding, Roach's kernels/strides)
    m   = ReLU(W_m2 ReLU(W_m1 meas))                   measurement encoder 6 -> 256 -> 256 (never adapted)
    z   = ReLU(W_z2 ReLU(W_z1 [flatten(H_6); m]))       tap latent: (1024 + 256) -> 512 -> 256
    p   = ReLU(W_p2 ReLU(W_p1 z))                       tap policy_head: 256 -> 256 -> 256
    alpha = softplus(W_a p),  beta = softplus(W_b p)    Beta over [0, 1]^2 (dim 0 accel, dim 1 steer)
    value = W_v2 ReLU(W_v1 z)                           256 -> 256 -> 1

The pieces are public attributes (`conv_blocks`, `measurement_encoder`, `latent_layer`, `policy_layer`,
`alpha_head`, `beta_head`, `value_head`) so that the DriveAdapter model can run the frozen teacher layer by
layer with an adapter after every tap.
"""
from __future__ import annotations

from dataclasses import dataclass, asdict

import torch
import torch.nn as nn

from schemas.bev import BevLayout
from schemas.errors import SchemaError
from schemas.taps import CONV_TAPS, HIDDEN, MEASUREMENT_DIM, ROACH_CONVS, flat_conv_dim, tap_shapes


@dataclass(frozen=True)
class RoachConfig:
    """What it takes to rebuild a RoachNet (stored in every checkpoint)."""

    in_channels: int
    bev_size: int
    hidden: int = HIDDEN
    measurement_dim: int = MEASUREMENT_DIM

    @staticmethod
    def from_layout(layout: BevLayout) -> "RoachConfig":
        return RoachConfig(in_channels=layout.num_channels, bev_size=layout.size_px)

    def to_dict(self) -> dict:
        return asdict(self)


def _mlp(*dims: int) -> nn.Sequential:
    """Linear layers, each followed by ReLU (Roach puts a ReLU after every hidden linear)."""
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers)


class RoachNet(nn.Module):
    def __init__(self, layout: BevLayout | None = None, config: RoachConfig | None = None):
        super().__init__()
        if config is None:
            if layout is None:
                raise SchemaError("RoachNet needs a BEV layout or a RoachConfig")
            config = RoachConfig.from_layout(layout)
        if min(tap_shapes(config.bev_size)[CONV_TAPS[-1]][1:]) < 1:
            raise SchemaError(f"a {config.bev_size} px BEV is too small for Roach's six convs (at least 141 px)")
        self.config = config
        self.layout = layout
        h = config.hidden
        convs = []
        in_ch = config.in_channels
        for spec in ROACH_CONVS:
            convs.append(nn.Sequential(nn.Conv2d(in_ch, spec.out_ch, spec.kernel, spec.stride), nn.ReLU()))
            in_ch = spec.out_ch
        self.conv_blocks = nn.ModuleList(convs)
        self.flat_dim = flat_conv_dim(config.bev_size)
        self.measurement_encoder = _mlp(config.measurement_dim, h, h)
        self.latent_layer = _mlp(self.flat_dim + h, 2 * h, h)
        self.policy_layer = _mlp(h, h, h)
        self.alpha_head = nn.Sequential(nn.Linear(h, 2), nn.Softplus())
        self.beta_head = nn.Sequential(nn.Linear(h, 2), nn.Softplus())
        self.value_head = nn.Sequential(nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 1))

    # ------------------------------------------------------------------ pieces
    @staticmethod
    def bev_to_input(bev: torch.Tensor) -> torch.Tensor:
        """uint8 masks -> [0, 1]; a float BEV (e.g. the student's merged prediction) is taken as already scaled.

        A batch comes out channels-last (the same values, stored channel-fastest): the convs that follow run
        1.5-1.9x faster so on a CPU (forward + backward of the teacher, bench/teacher.py), mostly the first,
        whose 15 input channels are too few for the default layout's kernels."""
        if bev.ndim == 4:
            bev = bev.contiguous(memory_format=torch.channels_last)  # uint8 first: a quarter of the bytes to move
        # in place: the BEV is the biggest tensor of the forward pass and the copy is the memory-bound part
        return bev.float().mul_(1.0 / 255.0) if bev.dtype == torch.uint8 else bev

    def latent(self, cnn_last: torch.Tensor, measurement_feature: torch.Tensor) -> torch.Tensor:
        return self.latent_layer(torch.cat([cnn_last.flatten(1), measurement_feature], dim=1))

    def heads(self, latent: torch.Tensor, policy: torch.Tensor) -> dict[str, torch.Tensor]:
        """alpha, beta from the policy feature; value from the latent (Roach's actor-critic split)."""
        return {"alpha": self.alpha_head(policy), "beta": self.beta_head(policy),
                "value": self.value_head(latent).squeeze(-1)}

    @property
    def tap_shapes(self) -> dict[str, tuple[int, ...]]:
        return tap_shapes(self.config.bev_size)

    # ------------------------------------------------------------------ forward
    def forward(self, bev: torch.Tensor, measurements: torch.Tensor,
                return_taps: bool = False) -> dict[str, torch.Tensor]:
        expected = (self.config.in_channels, self.config.bev_size, self.config.bev_size)
        if tuple(bev.shape[1:]) != expected:
            raise SchemaError(f"teacher expects BEV of shape (B, {', '.join(map(str, expected))}), "
                              f"got {tuple(bev.shape)}")
        taps: dict[str, torch.Tensor] = {}
        x = self.bev_to_input(bev)
        for name, block in zip(CONV_TAPS, self.conv_blocks):
            x = block(x)
            taps[name] = x
        m = self.measurement_encoder(measurements.float())
        z = self.latent(x, m)
        p = self.policy_layer(z)
        out = self.heads(z, p)
        if return_taps:
            taps["latent"] = z
            taps["policy_head"] = p
            out["taps"] = taps
        return out


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
