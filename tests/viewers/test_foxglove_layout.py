"""The shipped Foxglove layout stays in sync with the topics the MCAP writer makes (the app itself cannot run
here, so the layout is checked against the channel plan and a real shard)."""
from __future__ import annotations

import json

from mcap.reader import make_reader
from typer.testing import CliRunner

from cli.main import app
from datatools.store.mcap.channels import ChannelPlan
from datatools.store.mcap.layout import SHIPPED_LAYOUT, dumps, foxglove_layout, layout_topics
from schemas import FrameSchema
from helpers.store import episodes, small_schema, write


def _leaves(node):
    return [node] if isinstance(node, str) else _leaves(node["first"]) + _leaves(node["second"])


def test_shipped_layout_is_the_one_the_channel_plan_gives():
    # if this fails, topics changed: regenerate with `python -m datatools.store.mcap.layout`
    assert SHIPPED_LAYOUT.read_text() == dumps(foxglove_layout(FrameSchema()))


def test_layout_opens_cameras_3d_colour_bev_and_plots_of_existing_topics():
    schema = FrameSchema()
    layout = json.loads(SHIPPED_LAYOUT.read_text())
    plan = ChannelPlan(schema)
    topics = set(plan.by_topic)
    assert layout_topics(layout) <= topics
    cfg = layout["configById"]
    assert sorted(_leaves(layout["layout"])) == sorted(cfg)  # every configured panel is placed, once
    cams = {c["imageMode"]["imageTopic"] for k, c in cfg.items() if k.startswith("Image!camera_")}
    assert cams == {f"/camera/{c.name}/image" for c in schema.config.cameras} and len(cams) == 4
    assert all(c["imageMode"]["calibrationTopic"] in topics for k, c in cfg.items() if k.startswith("Image!camera_"))
    assert {"/lidar/points", "/route", "/bev"} <= set(cfg["3D!scene"]["topics"])
    assert cfg["Image!bev_colour"]["imageMode"]["imageTopic"] == "/bev/colour"
    paths = [p["value"] for k, c in cfg.items() if k.startswith("Plot!") for p in c["paths"]]
    record = plan.frame_record.json_schema()
    for p in paths:  # each plot path resolves in the /frame record's JSON schema
        node = record
        parts = p.removeprefix("/frame.").replace("]", "").split(".")
        for part in parts:
            name, _, index = part.partition("[")
            node = node["properties"][name]
            if index:
                assert node["type"] == "array" and int(index) < node["maxItems"]
                node = node["items"]
        assert node["type"] in ("number", "boolean", "integer")
    assert {"/frame.speed", "/frame.action.final[0]", "/frame.action.teacher[1]", "/frame.rule_override"} <= set(paths)


def test_cli_writes_the_layout_and_a_layout_for_a_dataset(tmp_path):
    out = tmp_path / "layout.json"
    r = CliRunner().invoke(app, ["foxglove-layout", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_text() == SHIPPED_LAYOUT.read_text()
    schema = small_schema()  # one camera
    write(tmp_path / "ds", schema, episodes(schema, 1, 2), fmt="mcap")
    out2 = tmp_path / "one.json"
    r = CliRunner().invoke(app, ["foxglove-layout", "--root", str(tmp_path / "ds"), "-o", str(out2)])
    assert r.exit_code == 0, r.output
    layout = json.loads(out2.read_text())
    (shard,) = (tmp_path / "ds" / "shards").glob("*.mcap")
    with open(shard, "rb") as f:  # the topics of a real shard
        real = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    assert layout_topics(layout) <= real and "/camera/front/image" in layout_topics(layout)
    assert not any("back" in t for t in layout_topics(layout))
    r = CliRunner().invoke(app, ["foxglove-layout", "--root", str(tmp_path / "nothing"), "-o", str(out2)])
    assert r.exit_code != 0 and "Traceback" not in r.output
