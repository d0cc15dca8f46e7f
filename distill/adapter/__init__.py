"""Adapters and the DriveAdapter model (frozen teacher + an adapter after every tap)."""
from .modules import Adapter1d, Adapter2d, RawFeaturePyramid, SqueezeExcitation
from .model import DriveAdapter, ADAPTED_TAPS
