"""The navigation input every agent gets (as CARLA's route waypoints): the planned route ahead, resampled.

The privileged BEV's route channel is drawn from exactly these waypoints, so a sensor-only agent can draw the
same route mask itself (DriveAdapter draws the route rather than predicting it)."""
from __future__ import annotations

import numpy as np

NUM_WAYPOINTS = 32
WAYPOINT_SPACING_M = 1.5  # 32 x 1.5 m = 48 m: past the far corner of the 192 px (30.4 m ahead) view


def route_waypoints(route_ego: np.ndarray, n: int = NUM_WAYPOINTS, spacing_m: float = WAYPOINT_SPACING_M) -> np.ndarray:
    """(K, 2) remaining route polyline in the ego frame -> (n, 2) points every `spacing_m` along it, starting at
    its first point; padded with the last point when the route ends sooner. An empty route gives zeros."""
    r = np.asarray(route_ego, dtype=np.float64).reshape(-1, 2)
    if len(r) == 0:
        return np.zeros((n, 2), np.float32)
    if len(r) == 1:
        return np.repeat(r.astype(np.float32), n, axis=0)
    seg = np.hypot(*np.diff(r, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    want = np.minimum(np.arange(n) * spacing_m, s[-1])
    x = np.interp(want, s, r[:, 0])
    y = np.interp(want, s, r[:, 1])
    return np.stack([x, y], -1).astype(np.float32)
