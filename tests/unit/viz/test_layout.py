"""The Foxglove layout shows only channels a recording has."""

from __future__ import annotations

import json

from schemas.arbiter import ArbiterState
from services.viz.bridge import CHANNELS, EGO_STATE_SCHEMA
from services.viz.layout import SCENE_TOPICS, write_layout


def panels(node):
    if isinstance(node, dict):
        if node.get("type") == "panel":
            yield node
        for value in node.values():
            yield from panels(value)
    elif isinstance(node, list):
        for value in node:
            yield from panels(value)


def test_layout_names_only_recorded_channels_and_fields(tmp_path):
    data = json.loads(write_layout(tmp_path / "x" / "lead.layout.json").read_text())
    found = {p["panelType"]: p for p in panels(data)}
    assert {"ThreeDee", "Image", "Log", "Plot", "StateTransitions", "RawMessages"} <= (
        set(found)
    )
    three = found["ThreeDee"]["config"]
    assert set(three["topics"]) == set(SCENE_TOPICS) <= set(CHANNELS)
    assert three["followTf"] == "ego" and three["fixedFrame"] == "world"
    images = [
        p["config"]["imageMode"]["imageTopic"]
        for p in panels(data)
        if p["panelType"] == "Image"
    ]
    assert set(images) == {"/sensors/cameras", "/sensors/lidar_bev"}
    paths = [
        series["value"]
        for p in panels(data)
        if p["panelType"] in ("Plot", "StateTransitions")
        for series in p["config"]["paths"]
    ]
    fields = {
        "/ego/state": set(EGO_STATE_SCHEMA["properties"]),
        "/arbiter/state": set(ArbiterState.model_fields),
    }
    assert paths
    for path in paths:
        topic, field = path.split(".", 1)
        assert field in fields[topic], path
    assert found["RawMessages"]["config"]["topicPath"] in CHANNELS
