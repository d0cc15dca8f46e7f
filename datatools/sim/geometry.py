"""Polylines with arc length: resampling, projection, interpolation, heading and curvature.

Routes, lane centre lines and predicted actor paths are all polylines; the simulator, the expert and the
safety rule share these few operations.
"""
from __future__ import annotations

import numpy as np


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def arc_length(pts: np.ndarray) -> np.ndarray:
    """(K,) cumulative arc length of a (K, 2) polyline, starting at 0."""
    if len(pts) == 0:
        return np.zeros(0)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def drop_duplicates(pts: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Remove consecutive points closer than eps (joined lanes repeat their shared end point)."""
    if len(pts) < 2:
        return pts
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > eps])
    return pts[keep]


def resample(pts: np.ndarray, step: float) -> np.ndarray:
    """Polyline resampled at a fixed arc-length step; the last point is kept exactly."""
    pts = drop_duplicates(np.asarray(pts, dtype=np.float64))
    if len(pts) < 2:
        return pts.copy()
    s = arc_length(pts)
    n = max(int(np.ceil(s[-1] / step)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], -1)


def point_at(pts: np.ndarray, s_cum: np.ndarray, s) -> np.ndarray:
    """Point(s) at arc length s (clamped to the polyline)."""
    s = np.clip(s, 0.0, s_cum[-1])
    return np.stack([np.interp(s, s_cum, pts[:, 0]), np.interp(s, s_cum, pts[:, 1])], -1)


def headings(pts: np.ndarray) -> np.ndarray:
    """(K,) heading of each vertex (direction of the next segment; the last repeats the previous)."""
    if len(pts) < 2:
        return np.zeros(len(pts))
    d = np.diff(pts, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def curvature(pts: np.ndarray, s_cum: np.ndarray) -> np.ndarray:
    """(K,) signed curvature (1/m, positive = turning left) from heading change per arc length."""
    if len(pts) < 3:
        return np.zeros(len(pts))
    h = headings(pts)
    dh = wrap_angle(np.diff(h))
    ds = np.maximum(np.diff(s_cum), 1e-6)
    k = dh / ds
    k = np.concatenate([k, k[-1:]])
    # a 3-tap average removes the alternating error of heading differences on sampled arcs
    return np.convolve(np.pad(k, 1, mode="edge"), np.ones(3) / 3, mode="valid")


def project(pts: np.ndarray, s_cum: np.ndarray, q: np.ndarray, lo: int = 0, hi: int | None = None):
    """Closest point on polyline segments [lo, hi) to point q: (arc length, signed lateral offset, segment).

    Lateral offset is positive when q lies to the left of the polyline direction.
    """
    hi = len(pts) - 1 if hi is None else min(hi, len(pts) - 1)
    lo = max(0, min(lo, hi - 1))
    if hi <= lo:
        return 0.0, float(np.linalg.norm(q - pts[0])), 0
    a = pts[lo:hi]
    d = pts[lo + 1:hi + 1] - a
    L2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", q - a, d) / L2, 0.0, 1.0)
    c = a + t[:, None] * d
    dist2 = np.einsum("ij,ij->i", q - c, q - c)
    i = int(np.argmin(dist2))
    seg = lo + i
    s = s_cum[seg] + t[i] * np.sqrt(L2[i])
    cross = d[i, 0] * (q[1] - a[i, 1]) - d[i, 1] * (q[0] - a[i, 0])
    lat = float(np.sqrt(dist2[i])) * (1.0 if cross >= 0 else -1.0)
    return float(s), lat, seg


def nearest_vertices(pts: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query point: (index of the nearest polyline vertex, its distance). Vectorised."""
    d2 = ((queries[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
    idx = np.argmin(d2, axis=1)
    return idx, np.sqrt(d2[np.arange(len(queries)), idx])
