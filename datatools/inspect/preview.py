"""`drivekit sim preview`: an expert episode as a video (or one PNG) of cameras, LiDAR top view and BEV."""
from __future__ import annotations

import functools
import math
from pathlib import Path

import cv2
import numpy as np

from schemas import FrameSchema, FrameSchemaConfig
from datatools.inspect.render import banner_strip, bev_colour, frame_lines, text_panel
from datatools.collect import CollectConfig, EpisodeRunner, EpisodePlan
from datatools.sim.expert import RuleBasedExpert

PANEL = 192  # px per panel row
OUTCOME_SECONDS = 2.0  # the last frames of a video that state the episode's outcome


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
        cv2.putText(img, f"camera {cam.name}", (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        cams.append(img)
    top = np.concatenate(cams, axis=1) if cams else np.zeros((PANEL // 2, 2 * PANEL, 3), np.uint8)
    lidar = lidar_top_view(frame["lidar.points"], frame["lidar.num_points"], schema) if "lidar.points" in frame \
        else np.zeros((schema.layout.size_px, schema.layout.size_px, 3), np.uint8)
    bev = bev_colour(frame["bev.masks"], schema)
    for img, name in ((lidar, "LiDAR from above"), (bev, "BEV (ground truth)")):
        cv2.putText(img, name, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    lines = [ln for ln in frame_lines(frame) if not ln.startswith("episode ")]
    txt = text_panel(lines, lidar.shape[0], PANEL)[: lidar.shape[0]]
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

    if cfg is None:
        cfg = CollectConfig(max_steps=max_steps, schema=(schema_config or FrameSchemaConfig()).with_(taps=()))
    cfg = replace(cfg, store_every=every, max_steps=max_steps if max_steps is not None else cfg.max_steps)
    runner = EpisodeRunner(cfg, policy if policy is not None else RuleBasedExpert())
    sink = _ListSink()
    outcome = runner.run(EpisodePlan(episode_id or f"preview-{scenario}-s{seed}", scenario, seed), sink)
    panels = [preview_panel(f, runner.schema) for f in sink.frames]
    # the last seconds of a video say how the episode ended
    words = f"outcome: {outcome.outcome}, route driven {100 * outcome.route_completion:.0f}%"
    n_last = max(1, int(round(OUTCOME_SECONDS * fps / every)))
    for i in range(max(0, len(panels) - n_last), len(panels)):
        panels[i] = np.concatenate([banner_strip(words, panels[i].shape[1]), panels[i]], axis=0)
    if len(panels) > n_last:  # every frame of a video the same size
        panels[:-n_last] = [np.pad(p, ((40, 0), (0, 0), (0, 0))) for p in panels[:-n_last]]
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
    return {"frames": len(panels), "written_frames": 1 if png else len(panels), "outcome": outcome.outcome,
            "route_completion": outcome.route_completion, "path": str(out)}
