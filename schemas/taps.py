"""The Roach teacher's feature taps (docs/reference.md#roach-teacher-network): names, conv specs and shapes."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ConvSpec:
    in_ch: int | None  # None: the BEV layout's channel count
    out_ch: int
    kernel: int
    stride: int


# The six convs of Roach's BEV encoder, every one followed by ReLU, no padding.
ROACH_CONVS: tuple[ConvSpec, ...] = (
    ConvSpec(None, 8, 5, 2),
    ConvSpec(8, 16, 5, 2),
    ConvSpec(16, 32, 5, 2),
    ConvSpec(32, 64, 3, 2),
    ConvSpec(64, 128, 3, 2),
    ConvSpec(128, 256, 3, 1),
)
CONV_TAPS: tuple[str, ...] = tuple(f"cnn{i}" for i in range(len(ROACH_CONVS)))
VECTOR_TAPS: dict[str, int] = {"latent": 256, "policy_head": 256}
ALL_TAPS: tuple[str, ...] = CONV_TAPS + tuple(VECTOR_TAPS)
HIDDEN = 256
MEASUREMENT_DIM = 6
PREVIOUS_ACTION_DIMS = 3  # measurements[:3]: the previous (throttle, steer, brake); then gear/5, vx, vy


def conv_out(size: int, kernel: int, stride: int) -> int:
    return (size - kernel) // stride + 1


def tap_shapes(bev_size: int = 192) -> dict[str, tuple[int, ...]]:
    """Shape of every tap for a square BEV input of `bev_size` px (batch axis excluded)."""
    shapes: dict[str, tuple[int, ...]] = {}
    s = bev_size
    for name, c in zip(CONV_TAPS, ROACH_CONVS):
        s = conv_out(s, c.kernel, c.stride)
        shapes[name] = (c.out_ch, s, s)
    for name, d in VECTOR_TAPS.items():
        shapes[name] = (d,)
    return shapes


def flat_conv_dim(bev_size: int = 192) -> int:
    c, h, w = tap_shapes(bev_size)[CONV_TAPS[-1]]
    return c * h * w
