"""Pictures for people: `show` / `video` frames labelled in words and units, channels the simulator never
produces hidden (and named once), nothing cut at the right edge, and videos that state the outcome at the end."""
from __future__ import annotations

import numpy as np
import pytest

from datatools.inspect import render as render_mod
from datatools.inspect.render import frame_lines, render_frame_grid
from schemas import COMMANDS, RULE_IDS, FrameSchema, FrameSchemaConfig
from schemas.synthetic import synthetic_episode


@pytest.fixture(scope="module")
def frame_and_schema():
    schema = FrameSchema(FrameSchemaConfig(cameras=(), lidar_max_points=16))
    frame = synthetic_episode(schema, "a-rather-long-episode-id-s12345", 3, seed=1)[2]
    return frame, schema


def test_measurements_and_actions_read_as_words_and_units(frame_and_schema):
    frame, _ = frame_and_schema
    frame = {**frame, "rule_override": True, "rule_id": 1, "command": 4}
    lines = frame_lines(frame)
    text = "\n".join(lines)
    assert "[" not in text, text  # no raw float lists
    assert any(ln.startswith("speed ") and ln.endswith(" m/s") for ln in lines)
    assert f"command: {COMMANDS[4].replace('_', ' ')}" in lines
    assert f"safety rule: overrode the policy ({RULE_IDS[1].replace('_', ' ')})" in lines
    applied = next(ln for ln in lines if ln.startswith("applied: "))
    t, s, b = (float(x) for x in np.asarray(frame["action.final"]).reshape(-1)[:3])
    assert applied == f"applied: throttle {t:.2f}, steer {s:+.2f}, brake {b:.2f}"
    assert any(ln.startswith("policy's own: throttle ") for ln in lines)
    assert "safety rule: did not fire" in frame_lines({**frame, "rule_override": False})


def test_absent_channels_are_hidden_and_named_once_and_text_is_never_cut(frame_and_schema, monkeypatch):
    frame, schema = frame_and_schema
    shown = []
    real_text_panel, real_label = render_mod.text_panel, render_mod._label
    monkeypatch.setattr(render_mod, "text_panel", lambda lines, h, w: shown.append(lines) or real_text_panel(lines, h, w))
    labels = []
    monkeypatch.setattr(render_mod, "_label", lambda img, text: labels.append(text) or real_label(img, text))
    img = render_frame_grid(frame, schema)
    absent = [c for c in schema.layout.channels if not c.produced]
    produced = [c for c in schema.layout.channels if c.produced]
    assert absent and len(labels) == 1 + len(produced) + len([t for t in render_mod.FEATURE_TAPS if f"teacher.{t}" in frame])
    assert not any("pedestrian" in t or "traffic" in t for t in labels)
    assert "vehicles, now" in labels and "vehicles, 1.5 s ago" in labels
    (lines,) = shown
    assert sum("not shown" in ln for ln in lines) == 1 and f"not shown: {len(absent)} BEV channels" in lines[-2]
    # the panel is as wide as its longest line: a long line widens the picture instead of being cut
    long = {**frame, "episode_id": "x" * 250}
    wide = render_frame_grid(long, schema)
    import cv2
    need = cv2.getTextSize("episode " + "x" * 250, render_mod.FONT, render_mod.TEXT_SCALE, 1)[0][0]
    assert wide.shape[1] > img.shape[1] and wide.shape[1] >= need


def test_the_grid_with_a_banner_states_it_on_top(frame_and_schema):
    frame, schema = frame_and_schema
    plain = render_frame_grid(frame, schema)
    marked = render_frame_grid(frame, schema, banner="outcome: collision, route driven 40%")
    assert marked.shape[0] == plain.shape[0] + 40 and marked.shape[1] == plain.shape[1]
    assert np.array_equal(marked[40:], plain)
    assert marked[:40].mean() > 20  # the red strip with white words


def test_an_episode_video_ends_stating_its_outcome(tmp_path):
    import imageio.v2 as imageio

    from datatools.inspect.preview import preview_episode

    r = preview_episode("highway", 0, tmp_path / "p.mp4", max_steps=30, fps=10.0)
    frames = [f for f in imageio.get_reader(str(tmp_path / "p.mp4"))]
    assert len(frames) == r["frames"] == r["written_frames"] == 30
    top = lambda f: f[:36].astype(float)  # noqa: E731  (the banner strip)
    assert top(frames[0]).mean() < 5 and top(frames[-1]).mean() > 20
    # red strip: the red channel dominates where there is no text
    assert top(frames[-1])[..., 0].mean() > 2 * top(frames[-1])[..., 2].mean()
