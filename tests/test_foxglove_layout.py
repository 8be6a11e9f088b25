"""deploy/foxglove/layout.json: what `omnirace foxglove layout` makes from the relay's topics, and every topic and
message path its panels name exists: a topic the relay publishes, a field its JSON Schema or Foxglove type has."""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

import pytest

pytest.importorskip("foxglove", reason="needs the Foxglove SDK: omnirace[foxglove]")

from services.foxglove.core import FOXGLOVE_TYPES, JSON_SCHEMAS, TOPICS, Topic
from services.foxglove.layout import text
from tests.support import REPO

LAYOUT = REPO / "deploy" / "foxglove" / "layout.json"


def panels(node: Any) -> list[dict[str, Any]]:
    if isinstance(node, dict):
        if node.get("type") == "panel":
            return [node]
        return [p for v in node.values() for p in panels(v)]
    if isinstance(node, list):
        return [p for v in node for p in panels(v)]
    return []


def has_path(schema: dict[str, Any], fields: list[str]) -> bool:
    for name in fields:
        props = schema.get("properties", {})
        if name not in props:
            return False
        schema = props[name]
    return True


def test_the_layout_file_is_what_the_relay_makes():
    assert LAYOUT.read_text() == text(), "stale: omnirace foxglove layout --write"
    done = subprocess.run([sys.executable, "-m", "tools.cli", "foxglove", "layout", "--check"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_every_panel_shows_the_relays_topics_and_fields():
    layout = json.loads(LAYOUT.read_text())
    found = {p["panelType"]: p for p in panels(layout["content"])}
    assert {"Image", "ThreeDee", "Plot", "StateTransitions", "RawMessages", "Map"} <= set(found)
    paths: list[str] = []
    topics: set[str] = set()
    for p in panels(layout["content"]):
        config = p.get("config") or {}
        if p["panelType"] == "Image":
            topics |= {config["imageMode"]["imageTopic"], *config["imageMode"]["annotations"]}
        if p["panelType"] in ("Plot", "StateTransitions"):
            paths += [s["value"] for s in config["paths"]]
        if p["panelType"] == "ThreeDee":
            topics |= set(config.get("topics", {}))
        if p["panelType"] == "RawMessages":
            topics.add(config["topicPath"])
        if p["panelType"] == "Map":
            topics.add(config["followTopic"])
    assert topics <= set(TOPICS), topics - set(TOPICS)
    assert {Topic.IMAGE, Topic.HAND, Topic.GESTURE, Topic.TRACK, Topic.PATH} <= topics
    assert len(paths) >= 8
    for path in paths:
        topic, *fields = path.split(".")
        assert topic in JSON_SCHEMAS, f"{path}: plots read the JSON channels"
        assert has_path(JSON_SCHEMAS[topic], fields), f"{path}: no such field in {topic}'s schema"
    assert all(t in FOXGLOVE_TYPES or t in JSON_SCHEMAS for t in topics)
