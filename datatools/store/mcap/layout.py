"""A Foxglove layout for drivekit MCAP shards, built from the same ChannelPlan the writer uses.

The package ships it for the default sensor setup (``foxglove_layout.json`` beside this module, written by
``python -m datatools.store.mcap.layout``); ``drivekit foxglove-layout`` writes it, or builds one for a
dataset's own cameras. Panels: one Image panel per camera (with its calibration), the 3D panel with the
LiDAR point cloud, the route line strip, the other vehicles and the BEV grid, the colour BEV, and plots of
speed, the applied and the policy's own actions, and ``rule_override``.
"""
from __future__ import annotations

import json
from pathlib import Path

from schemas.frame import FrameSchema

from .channels import FRAME_TOPIC, ChannelPlan

SHIPPED_LAYOUT = Path(__file__).with_name("foxglove_layout.json")

# (panel id, title, [(path, label)]) over the /frame JSON record (fields nest on their dots)
PLOTS = (
    ("Plot!speed", "speed (m/s)", [("speed", "speed")]),
    ("Plot!actions", "actions: applied (final) and the policy's own (teacher)",
     [("action.final[0]", "throttle"), ("action.final[1]", "steer"), ("action.final[2]", "brake"),
      ("action.teacher[0]", "teacher throttle"), ("action.teacher[1]", "teacher steer"),
      ("action.teacher[2]", "teacher brake")]),
    ("Plot!rule", "rule_override", [("rule_override", "rule_override"), ("rule_id", "rule_id")]),
)
SCENE_TOPICS = ("/lidar/points", "/route", "/objects/boxes", "/bev")


def _split(first, second, direction: str, pct: float = 50.0):
    return {"first": first, "second": second, "direction": direction, "splitPercentage": pct}


def _stack(ids: list[str], direction: str):
    """Panels side by side (or one above the other), equal shares."""
    if len(ids) == 1:
        return ids[0]
    return _split(ids[0], _stack(ids[1:], direction), direction, 100.0 / len(ids))


def foxglove_layout(schema: FrameSchema | None = None) -> dict:
    """The layout for shards of `schema` (default: the default sensor setup); names only topics it has."""
    schema = schema or FrameSchema()
    plan = ChannelPlan(schema)
    topics = set(plan.by_topic)
    config: dict = {}
    cams = []
    for cam in schema.config.cameras:
        image = f"/camera/{cam.name}/image"
        if image not in topics:
            continue
        pid = f"Image!camera_{cam.name}"
        config[pid] = {"imageMode": {"imageTopic": image, "calibrationTopic": f"/camera/{cam.name}/calibration"
                                     if f"/camera/{cam.name}/calibration" in topics else None},
                       "foxglovePanelTitle": f"{cam.name} camera"}
        cams.append(pid)
    scene = {t: {"visible": True} for t in SCENE_TOPICS if t in topics}
    if "/lidar/points" in scene:
        scene["/lidar/points"].update({"colorMode": "colormap", "colorField": "z", "colorMap": "turbo", "pointSize": 3})
    if "/bev" in scene:
        scene["/bev"].update({"colorField": "road", "colorMode": "gradient", "minColor": "#00000000",
                              "maxColor": "#5a5a5a80"})
    config["3D!scene"] = {"followMode": "follow-pose", "topics": scene, "foxglovePanelTitle": "3D: LiDAR, route, "
                          "vehicles, BEV grid (pick an episode's ego as display frame)",
                          "cameraState": {"distance": 60, "perspective": True, "phi": 50, "thetaOffset": 90}}
    bottom = ["3D!scene"]
    if "/bev/colour" in topics:
        config["Image!bev_colour"] = {"imageMode": {"imageTopic": "/bev/colour"}, "foxglovePanelTitle": "colour BEV"}
        bottom.append("Image!bev_colour")
    record = plan.frame_record.fields
    plots = []
    for pid, title, paths in PLOTS:
        series = [{"value": f"{FRAME_TOPIC}.{p}", "enabled": True, "timestampMethod": "receiveTime", "label": label}
                  for p, label in paths if p.split("[")[0] in record]
        if series:
            config[pid] = {"paths": series, "showLegend": True, "legendDisplay": "floating",
                           "foxglovePanelTitle": title}
            plots.append(pid)
    left = _split(_stack(cams, "row"), _stack(bottom, "row"), "column", 35.0) if cams else _stack(bottom, "row")
    layout = _split(left, _stack(plots, "column"), "row", 72.0) if plots else left
    return {"configById": config, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": layout}


def layout_topics(layout: dict) -> set[str]:
    """Every topic a layout names (image, calibration and 3D topics, and the topic of each plot path)."""
    out = set()
    for cfg in layout["configById"].values():
        mode = cfg.get("imageMode", {})
        out.update(t for t in (mode.get("imageTopic"), mode.get("calibrationTopic")) if t)
        out.update(cfg.get("topics", {}))
        out.update(FRAME_TOPIC for p in cfg.get("paths", []) if p["value"].startswith(FRAME_TOPIC + "."))
    return out


def dumps(layout: dict) -> str:
    return json.dumps(layout, indent=2) + "\n"


if __name__ == "__main__":  # regenerate the shipped file
    SHIPPED_LAYOUT.write_text(dumps(foxglove_layout()))
    print(f"wrote {SHIPPED_LAYOUT}")
