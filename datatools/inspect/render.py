"""Pictures of frames: a labelled grid (cameras, a colour BEV, every BEV channel, teacher feature maps,
the measurements and actions), and an episode exported as a video."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from schemas import FrameSchema, SchemaError

TILE = 192
CAMERA_HEIGHT = 144
COLUMNS = 8
FEATURE_TAPS = ("cnn0", "cnn1", "cnn2", "cnn3")
# colour BEV in Roach's style: (channel prefix, BGR)
BEV_COLOURS = (("road", (90, 90, 90)), ("route", (200, 120, 40)), ("lane", (255, 255, 255)),
               ("vehicle.t-1", (40, 180, 40)), ("pedestrian.t-1", (40, 200, 220)), ("tl.t-1", (40, 40, 220)))


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = np.ascontiguousarray(img)
    cv2.rectangle(img, (0, 0), (img.shape[1], 14), (0, 0, 0), -1)
    cv2.putText(img, text, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _grey_tile(channel: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.resize(channel, (TILE, TILE), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2BGR)


def bev_colour(masks: np.ndarray, schema: FrameSchema) -> np.ndarray:
    """The BEV as one BGR picture (later layers drawn over earlier ones)."""
    names = schema.layout.channel_names
    out = np.zeros(masks.shape[1:] + (3,), np.uint8)
    for name, colour in BEV_COLOURS:
        if name in names:
            m = masks[names.index(name)] > 0
            out[m] = colour
    return out


def _feature_tile(x: np.ndarray, name: str) -> np.ndarray:
    """A conv tap as a heat map: mean over channels, scaled to its own max (post-ReLU, so >= 0)."""
    a = np.asarray(x, np.float32).mean(axis=0)
    a = a / (a.max() + 1e-8) * 255
    img = cv2.applyColorMap(a.astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    return _label(cv2.resize(img, (TILE, TILE), interpolation=cv2.INTER_NEAREST), f"{name} mean of {x.shape[0]}")


def _text_tile(frame: dict) -> np.ndarray:
    img = np.zeros((TILE, TILE * 2, 3), np.uint8)
    lines = []
    for k in ("episode_id", "step", "speed", "command", "action.final", "action.teacher", "rule_override",
              "rule_id", "route.completion", "event.collision"):
        if k in frame:
            v = frame[k]
            if not isinstance(v, str):
                a = np.asarray(v)
                v = np.round(a, 3).tolist() if a.dtype.kind == "f" else a.tolist()
            lines.append(f"{k}: {v}")
    for i, line in enumerate(lines):
        cv2.putText(img, line, (6, 18 + 17 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (230, 230, 230), 1, cv2.LINE_AA)
    return img


def _rows(tiles: list[np.ndarray], width: int) -> list[np.ndarray]:
    rows, row, w = [], [], 0
    for t in tiles:
        if row and w + t.shape[1] > width:
            rows.append(row)
            row, w = [], 0
        row.append(t)
        w += t.shape[1]
    if row:
        rows.append(row)
    out = []
    for r in rows:
        h = max(t.shape[0] for t in r)
        line = np.concatenate([np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in r], axis=1)
        out.append(np.pad(line, ((0, 0), (0, width - line.shape[1]), (0, 0))))
    return out


def render_frame_grid(frame: dict, schema: FrameSchema, features: tuple[str, ...] = FEATURE_TAPS) -> np.ndarray:
    """An RGB uint8 picture of one frame: cameras, colour BEV, each BEV channel labelled, a few teacher maps."""
    tiles_top = []
    for cam in schema.config.cameras:
        key = f"camera.{cam.name}.image"
        if key in frame:
            img = cv2.cvtColor(np.asarray(frame[key], np.uint8), cv2.COLOR_RGB2BGR)
            w = round(img.shape[1] * CAMERA_HEIGHT / img.shape[0])
            tiles_top.append(_label(cv2.resize(img, (w, CAMERA_HEIGHT), interpolation=cv2.INTER_AREA), cam.name))
    tiles = []
    if "bev.masks" in frame:
        masks = np.asarray(frame["bev.masks"], np.uint8)
        if masks.shape != schema.layout.shape:
            raise SchemaError(f"bev.masks has shape {masks.shape}, "
                              f"layout {schema.layout.name} is {schema.layout.shape}")
        tiles.append(_label(cv2.resize(bev_colour(masks, schema), (TILE, TILE), interpolation=cv2.INTER_NEAREST), "BEV"))
        for ch, c in zip(masks, schema.layout.channels):
            tiles.append(_label(_grey_tile(ch), c.name + ("" if c.produced else " (n/a)")))
    for tap in features:
        key = f"teacher.{tap}"
        if key in frame and np.ndim(frame[key]) == 3:
            tiles.append(_feature_tile(frame[key], tap))
    tiles.append(_text_tile(frame))
    width = max(TILE * COLUMNS, sum(t.shape[1] for t in tiles_top))
    rows = _rows(tiles_top, width) + _rows(tiles, width)
    return cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_BGR2RGB)


def save_png(img: np.ndarray, path) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise SchemaError(f"could not write {path}")


def export_episode_video(root, episode_id: str, path, fps: float | None = None, scale: float = 0.5,
                         features: tuple[str, ...] = ("cnn1", "cnn3"), on_frame=None) -> int:
    """Write one episode as an mp4 of frame grids; returns the number of frames written.
    `on_frame(done, total)`, if given, after each frame."""
    import imageio.v2 as imageio

    from datatools.store.reader import Dataset, open_dataset
    ds = root if isinstance(root, Dataset) else open_dataset(root)
    fps = fps or ds.manifest.fps or 2.0
    fields = [f.name for f in ds.schema if not f.name.startswith("teacher.cnn")
              or f.name.split(".", 1)[1] in features]
    n = 0
    writer = None
    ids = ds.episodes["episode_id"].to_pylist()
    total = int(ds.episodes["num_frames"][ids.index(episode_id)].as_py()) if episode_id in ids else 0
    try:
        for frame in ds.episode_frames(episode_id, fields):
            img = render_frame_grid(frame, ds.schema, features)
            if scale != 1:
                img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            h, w = (math.ceil(d / 16) * 16 for d in img.shape[:2])  # codecs want multiples of 16
            img = np.pad(img, ((0, h - img.shape[0]), (0, w - img.shape[1]), (0, 0)))
            if writer is None:
                Path(path).parent.mkdir(parents=True, exist_ok=True)
                writer = imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7, macro_block_size=16)
            writer.append_data(img)
            n += 1
            if on_frame is not None:
                on_frame(n, total)
    finally:
        if writer is not None:
            writer.close()
    return n
