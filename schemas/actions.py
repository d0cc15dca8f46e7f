"""Action conventions shared by every policy, the rule, the collector and the trainer.

Two forms are stored (docs/design.md#conventions):
- the Roach/CARLA triple (throttle [0, 1], steer [-1, 1], brake [0, 1]);
- the sim-native pair (accel [-1, 1], steer [-1, 1]), the normalised continuous action of highway-env.

Steer sign: positive steer turns LEFT (yaw increases, ISO 8855) in both forms. The simulator boundary
(datatools/sim) converts to highway-env's screen frame (y down), nowhere else.
"""
from __future__ import annotations

import numpy as np


def native_to_triple(native) -> np.ndarray:
    """(accel, steer) in [-1, 1] -> (throttle, steer, brake): accel >= 0 is throttle, < 0 is brake."""
    a, s = float(np.clip(native[0], -1, 1)), float(np.clip(native[1], -1, 1))
    return np.array([max(a, 0.0), s, max(-a, 0.0)], dtype=np.float32)


def triple_to_native(triple) -> np.ndarray:
    t, s, b = (float(x) for x in triple)
    a = t if b <= 0 else -b
    return np.array([np.clip(a, -1, 1), np.clip(s, -1, 1)], dtype=np.float32)


def beta_mode(alpha, beta):
    """Mode of Beta(alpha, beta) on [0, 1] with Roach's fallbacks where it is not unimodal, for numpy arrays (float32
    out) and torch tensors alike (same dtype out, differentiable): the one statement of the action a Beta drives.

    alpha > 1, beta > 1: (alpha - 1) / (alpha + beta - 2); alpha <= 1 < beta: 0; beta <= 1 < alpha: 1;
    both <= 1: the mean alpha / (alpha + beta) (Roach uses 0.5 there; the mean keeps the sign of the skew).
    """
    tensor = hasattr(alpha, "clamp")  # a torch tensor; schemas does not import torch
    if not tensor:
        alpha = np.asarray(alpha, dtype=np.float64)
        beta = np.asarray(beta, dtype=np.float64)
    denom = alpha + beta - 2  # > 0 wherever the mode is taken; kept away from 0 elsewhere
    mode = (alpha - 1) / (denom.clamp(min=1e-6) if tensor else np.maximum(denom, 1e-6))
    mean = alpha / (alpha + beta)
    if tensor:
        zero, one, where = mode.new_zeros(mode.shape), mode.new_ones(mode.shape), lambda c, a, b: a.where(c, b)
    else:
        zero, one, where = 0.0, 1.0, np.where
    out = where((alpha > 1) & (beta > 1), mode,
          where((alpha <= 1) & (beta > 1), zero,
          where((beta <= 1) & (alpha > 1), one, mean)))
    return out.clamp(0, 1) if tensor else np.clip(out, 0.0, 1.0).astype(np.float32)


def beta_to_native(alpha, beta) -> np.ndarray:
    """Teacher output -> native action: Beta mode in [0, 1] rescaled to [-1, 1] (dim 0 accel, dim 1 steer)."""
    return beta_mode(alpha, beta) * 2.0 - 1.0
