"""A small real drive for the viewer and export tests: two highway-env episodes collected into an MCAP dataset."""
from __future__ import annotations

import functools
import time

from datatools.collect import CollectConfig, collect, plan_episodes
from datatools.sim.expert import RuleBasedExpert
from schemas import CameraConfig, FrameSchemaConfig

VIEW_SCHEMA = FrameSchemaConfig(cameras=(CameraConfig("front", width=64, height=48, x=1.5),
                                         CameraConfig("back", width=64, height=48, x=-1.6, yaw_deg=180.0)),
                                lidar_max_points=512, taps=())


def collect_drive(root, fmt: str = "mcap", max_steps: int = 25) -> tuple[int, int]:
    """Collect two short episodes into `root`; returns the wall clock (ns) before and after."""
    t0 = time.time_ns()
    s = collect(root, plan_episodes([("highway", 3), ("merge", 4)]), CollectConfig(max_steps=max_steps, schema=VIEW_SCHEMA),
                functools.partial(RuleBasedExpert), fmt=fmt, workers=1, progress=False)
    assert s.done == 2 and s.failed == 0
    return t0, time.time_ns()
