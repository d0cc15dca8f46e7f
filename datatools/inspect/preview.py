"""`drivekit sim preview`: an expert episode as a video (or one PNG) of cameras, LiDAR top view and BEV."""
from __future__ import annotations

import functools
import math
from pathlib import Path

import cv2
import numpy as np

from schemas import FrameSchema, FrameSchemaConfig
from datatools.inspect.render import bev_colour

PANEL = 192  # px per panel row


class _ListSink:
    def __init__(self):
        self.frames: list[dict] = []

    def begin_episode(self, meta): ...

    def write_frame(self, frame):
        self.frames.append(frame)

    def end_episode(self, outcome):
        self.outcome = outcome

    def abort_episode(self): ...


def lidar_top_view(points: np.ndarray, num_points: int, schema: FrameSchema) -> np.ndarray:
    """LiDAR points in the BEV's window (same scale and ego position), coloured by height (BGR)."""
    lay = schema.layout
    img = np.zeros((lay.size_px, lay.size_px, 3), np.uint8)
    p = points[: int(num_points)]
    if len(p):
        u = (lay.size_px / 2 - p[:, 1] * lay.px_per_m).astype(int)
        v = (lay.size_px - lay.ego_from_bottom_px - p[:, 0] * lay.px_per_m).astype(int)
        ok = (u >= 0) & (u < lay.size_px) & (v >= 0) & (v < lay.size_px)
        z = np.clip((p[ok, 2] + 0.5) / 2.5, 0, 1)
        colours = cv2.applyColorMap((z * 255).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0]
        img[v[ok], u[ok]] = colours
    cv2.circle(img, (lay.size_px // 2, lay.size_px - lay.ego_from_bottom_px), 3, (255, 255, 255), -1)
    return img


def preview_panel(frame: dict, schema: FrameSchema) -> np.ndarray:
    """One frame as a BGR picture: camera images on top, LiDAR top view and colour BEV below."""
    cams = []
    for cam in schema.config.cameras:
        if f"camera.{cam.name}.image" not in frame:  # a privileged agent's run renders no sensors
            continue
        img = cv2.cvtColor(frame[f"camera.{cam.name}.image"], cv2.COLOR_RGB2BGR)
        h = PANEL // 2
        img = cv2.resize(img, (int(img.shape[1] * h / img.shape[0]), h))
        cv2.putText(img, cam.name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        cams.append(img)
    top = np.concatenate(cams, axis=1) if cams else np.zeros((PANEL // 2, 2 * PANEL, 3), np.uint8)
    lidar = lidar_top_view(frame["lidar.points"], frame["lidar.num_points"], schema) if "lidar.points" in frame \
        else np.zeros((schema.layout.size_px, schema.layout.size_px, 3), np.uint8)
    bev = bev_colour(frame["bev.masks"], schema)
    txt = np.zeros((PANEL, PANEL, 3), np.uint8)
    lines = [f"step {int(frame['step'])}", f"speed {float(frame['speed']):.1f} m/s",
             "final t/s/b " + " ".join(f"{x:+.2f}" for x in frame["action.final"]),
             f"rule {'OVERRIDE' if frame['rule_override'] else '-'}",
             f"route {100 * float(frame['route.completion']):.0f}%"]
    for i, line in enumerate(lines):
        cv2.putText(txt, line, (6, 20 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    bottom = np.concatenate([lidar, bev, txt], axis=1)
    w = max(top.shape[1], bottom.shape[1])
    pad = lambda a: np.pad(a, ((0, 0), (0, w - a.shape[1]), (0, 0)))  # noqa: E731
    return np.concatenate([pad(top), pad(bottom)], axis=0)


def preview_episode(scenario: str, seed: int, out, *, png: bool = False, max_steps: int | None = None,
                    every: int = 1, fps: float = 10.0, schema_config: FrameSchemaConfig | None = None,
                    policy=None, cfg=None, episode_id: str | None = None) -> dict:
    """Drive one episode and write it as mp4, or its middle frame as PNG. By default the rule-based expert
    (+ the safety rule) drives; `policy` and `cfg` (a CollectConfig, e.g. closed-loop evaluation's) drive
    any agent exactly as the collector would (a sensor-only agent still sees only its sensors)."""
    from dataclasses import replace

    from datatools.collect import CollectConfig, EpisodeRunner, EpisodePlan
    from datatools.sim.expert import RuleBasedExpert

    if cfg is None:
        cfg = CollectConfig(max_steps=max_steps, schema=(schema_config or FrameSchemaConfig()).with_(taps=()))
    cfg = replace(cfg, store_every=every, max_steps=max_steps if max_steps is not None else cfg.max_steps)
    runner = EpisodeRunner(cfg, policy if policy is not None else RuleBasedExpert())
    sink = _ListSink()
    outcome = runner.run(EpisodePlan(episode_id or f"preview-{scenario}-s{seed}", scenario, seed), sink)
    panels = [preview_panel(f, runner.schema) for f in sink.frames]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if png:
        cv2.imwrite(str(out), panels[len(panels) // 2])
    else:
        import imageio.v2 as imageio

        h, w = (math.ceil(d / 16) * 16 for d in panels[0].shape[:2])
        with imageio.get_writer(str(out), fps=fps / every, codec="libx264", quality=7, macro_block_size=16) as wr:
            for p in panels:
                p = np.pad(p, ((0, h - p.shape[0]), (0, w - p.shape[1]), (0, 0)))
                wr.append_data(cv2.cvtColor(p, cv2.COLOR_BGR2RGB))
    return {"frames": len(panels), "outcome": outcome.outcome, "route_completion": outcome.route_completion,
            "path": str(out)}
