"""Pictures of frames: a labelled grid (cameras, a colour BEV, every BEV channel, teacher feature maps,
the measurements and actions), and an episode exported as a video."""
from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

from schemas import COMMANDS, RULE_IDS, FrameSchema, SchemaError
from schemas.errors import DrivekitError, disk_full, is_disk_full, short_reason
from datatools.bev.colour import BEV_COLOURS, bev_colour  # noqa: F401 (the palette, shared with viewers)
from datatools.store.reader import DatasetReader, open_dataset

TILE = 192
CAMERA_HEIGHT = 144
COLUMNS = 8
FEATURE_TAPS = ("cnn0", "cnn1", "cnn2", "cnn3")
# colour BEV in Roach's style: (channel prefix, BGR)


FONT = cv2.FONT_HERSHEY_SIMPLEX
TEXT_SCALE = 0.45
LINE_PX = 19


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = np.ascontiguousarray(img)
    cv2.rectangle(img, (0, 0), (img.shape[1], 17), (0, 0, 0), -1)
    cv2.putText(img, text, (3, 13), FONT, TEXT_SCALE, (255, 255, 255), 1, cv2.LINE_AA)
    return img


CHANNEL_WORDS = {"road": "road surface", "route": "route ahead", "lane": "lane markings"}
KIND_WORDS = {"vehicle": "vehicles", "pedestrian": "pedestrians", "tl": "traffic lights"}


def channel_label(c, layout) -> str:
    """A BEV channel's tile label in words: `vehicle.t-16: 1.5 s ago`, `road surface`."""
    if c.name in CHANNEL_WORDS:
        return CHANNEL_WORDS[c.name]
    kind = c.name.split(".")[0]
    if c.history is not None and layout.history_steps and layout.queue_hz:
        ago = (-layout.history_steps[c.history] - 1) / layout.queue_hz
        return f"{KIND_WORDS.get(kind, kind)}, {'now' if ago <= 0 else f'{ago:.1f} s ago'}"
    return c.name


def _action_words(a) -> str:
    t, s, b = (float(x) for x in np.asarray(a, np.float64).reshape(-1)[:3])
    return f"throttle {t:.2f}, steer {s:+.2f}, brake {b:.2f}"


def frame_lines(frame: dict) -> list[str]:
    """A frame's measurements and actions in words and units (what the text panel of a picture shows)."""
    lines = []
    if "episode_id" in frame:
        lines.append(f"episode {frame['episode_id']}")
    if "step" in frame:
        lines.append(f"policy step {int(frame['step'])}")
    if "speed" in frame:
        lines.append(f"speed {float(frame['speed']):.1f} m/s")
    if "command" in frame:
        c = int(frame["command"])
        lines.append(f"command: {COMMANDS.get(c, f'unknown ({c})').replace('_', ' ')}")
    if "route.completion" in frame:
        lines.append(f"route driven: {100 * float(frame['route.completion']):.0f}%")
    if "action.final" in frame:
        lines.append("applied: " + _action_words(frame["action.final"]))
    if "action.teacher" in frame:
        lines.append("policy's own: " + _action_words(frame["action.teacher"]))
    if "rule_override" in frame:
        if bool(frame["rule_override"]):
            why = RULE_IDS.get(int(frame.get("rule_id", 0)), "?").replace("_", " ")
            lines.append(f"safety rule: overrode the policy ({why})")
        else:
            lines.append("safety rule: did not fire")
    if "event.collision" in frame:
        lines.append("collision: yes" if bool(frame["event.collision"]) else "collision: no")
    return lines


def text_panel(lines: list[str], height: int, min_width: int) -> np.ndarray:
    """Lines of text on black, as wide as the longest line needs (never cut at the edge)."""
    width = max([min_width] + [cv2.getTextSize(ln, FONT, TEXT_SCALE, 1)[0][0] + 12 for ln in lines])
    height = max(height, 8 + LINE_PX * len(lines))
    img = np.zeros((height, width, 3), np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(img, line, (6, 18 + LINE_PX * i), FONT, TEXT_SCALE, (230, 230, 230), 1, cv2.LINE_AA)
    return img


def _grey_tile(channel: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.resize(channel, (TILE, TILE), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2BGR)


def _feature_tile(x: np.ndarray, name: str) -> np.ndarray:
    """A conv tap as a heat map: mean over channels, scaled to its own max (post-ReLU, so >= 0)."""
    a = np.asarray(x, np.float32).mean(axis=0)
    a = a / (a.max() + 1e-8) * 255
    img = cv2.applyColorMap(a.astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    return _label(cv2.resize(img, (TILE, TILE), interpolation=cv2.INTER_NEAREST),
                  f"teacher {name}, mean of {x.shape[0]} ch")


def _text_tile(frame: dict, notes: list[str]) -> np.ndarray:
    return text_panel(frame_lines(frame) + notes, TILE, TILE * 2)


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


def render_frame_grid(frame: dict, schema: FrameSchema, features: tuple[str, ...] = FEATURE_TAPS,
                      banner: str | None = None) -> np.ndarray:
    """An RGB uint8 picture of one frame: cameras, colour BEV, each BEV channel the simulator produces
    (labelled; the others are named once in the text panel), a few teacher maps, measurements and actions in
    words. `banner`: a line drawn large across the top (an episode's outcome on its last frames)."""
    tiles_top = []
    for cam in schema.config.cameras:
        key = f"camera.{cam.name}.image"
        if key in frame:
            img = cv2.cvtColor(np.asarray(frame[key], np.uint8), cv2.COLOR_RGB2BGR)
            w = round(img.shape[1] * CAMERA_HEIGHT / img.shape[0])
            tiles_top.append(_label(cv2.resize(img, (w, CAMERA_HEIGHT), interpolation=cv2.INTER_AREA), f"camera {cam.name}"))
    tiles = []
    notes = []
    if "bev.masks" in frame:
        masks = np.asarray(frame["bev.masks"], np.uint8)
        if masks.shape != schema.layout.shape:
            raise SchemaError(f"bev.masks has shape {masks.shape}, "
                              f"layout {schema.layout.name} is {schema.layout.shape}")
        tiles.append(_label(cv2.resize(bev_colour(masks, schema), (TILE, TILE), interpolation=cv2.INTER_NEAREST),
                            f"BEV, {schema.layout.size_px / schema.layout.px_per_m:.0f} m across"))
        absent = [c.name for c in schema.layout.channels if not c.produced]
        for ch, c in zip(masks, schema.layout.channels):
            if c.produced:
                tiles.append(_label(_grey_tile(ch), channel_label(c, schema.layout)))
        if absent:
            kinds = sorted({KIND_WORDS.get(n.split(".")[0], n.split(".")[0]) for n in absent})
            notes.append(f"not shown: {len(absent)} BEV channels ({', '.join(kinds)}),")
            notes.append("  which highway-env never has (always empty)")
    for tap in features:
        key = f"teacher.{tap}"
        if key in frame and np.ndim(frame[key]) == 3:
            tiles.append(_feature_tile(frame[key], tap))
    tiles.append(_text_tile(frame, notes))
    width = max(TILE * COLUMNS, sum(t.shape[1] for t in tiles_top), max(t.shape[1] for t in tiles))
    rows = _rows(tiles_top, width) + _rows(tiles, width)
    if banner:
        rows.insert(0, banner_strip(banner, width))
    return cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_BGR2RGB)


def banner_strip(text: str, width: int) -> np.ndarray:
    """A strip of large white text on dark red (BGR)."""
    img = np.zeros((40, width, 3), np.uint8)
    img[:] = (30, 30, 140)
    cv2.putText(img, text, (10, 28), FONT, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    return img


def save_png(img: np.ndarray, path) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise SchemaError(f"could not write {path}")


def export_episode_video(root, episode_id: str, path, fps: float | None = None, scale: float = 1.0,
                         features: tuple[str, ...] = FEATURE_TAPS, on_frame=None) -> int:
    """Write one episode as an mp4 of frame grids; returns the number of frames written.
    `on_frame(done, total)`, if given, after each frame."""
    import imageio.v2 as imageio

    ds = root if isinstance(root, DatasetReader) else open_dataset(root)
    fps = fps or ds.manifest.fps or 2.0
    fields = [f.name for f in ds.schema if not f.name.startswith("teacher.cnn")
              or f.name.split(".", 1)[1] in features]
    n = 0
    writer = None
    ids = ds.episodes["episode_id"].to_pylist()
    total, banner = 0, None
    if episode_id in ids:
        row = ds.episodes.slice(ids.index(episode_id), 1).to_pylist()[0]
        total = int(row["num_frames"])
        banner = f"outcome: {row['outcome']}, route driven {100 * float(row['route_completion']):.0f}%"
    last = max(1, int(round(2.0 * fps)))  # the last 2 seconds state the outcome
    path = Path(path)
    partial = path.with_name(f".{path.stem}.partial{path.suffix or '.mp4'}")  # renamed into place when whole
    try:
        for frame in ds.episode_frames(episode_id, fields):
            img = render_frame_grid(frame, ds.schema, features, banner=banner if n >= total - last else None)
            if banner and n < total - last:  # the same size as the frames with the banner
                img = np.pad(img, ((40, 0), (0, 0), (0, 0)))
            if scale != 1:
                img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            h, w = (math.ceil(d / 16) * 16 for d in img.shape[:2])  # codecs want multiples of 16
            img = np.pad(img, ((0, h - img.shape[0]), (0, w - img.shape[1]), (0, 0)))
            if writer is None:
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = imageio.get_writer(str(partial), fps=fps, codec="libx264", quality=7, macro_block_size=16,
                                            ffmpeg_log_level="quiet")
            writer.append_data(img)
            n += 1
            if on_frame is not None:
                on_frame(n, total)
        if writer is not None:
            w, writer = writer, None
            w.close()
            os.replace(partial, path)
    except BaseException as e:
        if writer is not None:
            try:
                writer.close()
            except Exception:  # ffmpeg already gone (its pipe broke): nothing more to flush
                pass
        partial.unlink(missing_ok=True)  # never a 0-byte or cut-short mp4
        if isinstance(e, DrivekitError) or not isinstance(e, (OSError, RuntimeError, ValueError)):
            raise
        if is_disk_full(e) or _nearly_full(path.parent):
            raise disk_full("video", e if getattr(e, "filename", None) else OSError(28, "", str(path)),
                            f"no mp4 was left behind ({n} frames had been encoded)") from None
        raise DrivekitError(f"video: ffmpeg could not write {path} ({short_reason(e)}); no mp4 was left behind") \
            from None
    return n


def _nearly_full(folder: Path) -> bool:
    """ffmpeg reports a full disk as a broken pipe: tell it by the free space left."""
    import shutil
    try:
        return shutil.disk_usage(folder).free < (1 << 20)
    except OSError:
        return False
