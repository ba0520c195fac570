"""The schemas lfbl embeds: the foxglove.* ones equal to Foxglove's published ones (descriptions
aside) and parseable by the rules Foxglove's ``parseJsonSchema`` applies, every JSON message valid
under its schema and every CDR message decoded by mcap-ros2-support; a log declares the topics it
writes and no other."""

from __future__ import annotations

import json

import pytest
from mcap.reader import SeekingReader

from lfbl_data import foxglove
from lfbl_data.schema import JSON_SCHEMAS, TOPICS
from tests.helpers import FIXTURES, check_against_schemas

PUBLISHED = FIXTURES / "foxglove"
IGNORED = {"description", "$comment"}


def structure(node):
    """A schema without its prose: what a parser acts on."""
    if isinstance(node, dict):
        return {k: structure(v) for k, v in node.items() if k not in IGNORED}
    if isinstance(node, list):
        return [structure(v) for v in node]
    return node


def parse_like_foxglove(node: dict, path: str = "root") -> None:
    """The checks Foxglove's parseJsonSchema makes while it builds a message tree: an object has
    ``properties``; an array has typed ``items``; an enum (``oneOf``) lists constants; every other
    node has a primitive type."""
    if "oneOf" in node:
        assert all("const" in option for option in node["oneOf"]), path
        return
    kind = node.get("type")
    if kind == "object":
        assert isinstance(node.get("properties"), dict), f"{path}: an object without properties"
        for name, child in node["properties"].items():
            parse_like_foxglove(child, f"{path}.{name}")
        assert set(node.get("required", [])) <= set(node["properties"]), path
    elif kind == "array":
        assert isinstance(node.get("items"), dict), f"{path}: an array without typed items"
        parse_like_foxglove(node["items"], f"{path}[]")
    else:
        assert kind in ("number", "integer", "boolean", "string"), f"{path}: type {kind!r}"


@pytest.mark.parametrize("title", ["foxglove.SceneUpdate", "foxglove.PoseInFrame", "foxglove.FrameTransform"])
def test_schema_equals_foxglove_published_one(title):
    published = json.loads((PUBLISHED / f"{title.removeprefix('foxglove.')}.json").read_text())
    assert structure(foxglove.schema_of(title)) == structure(published)


def test_every_embedded_schema_parses_and_every_message_validates(fixture_log):
    with open(fixture_log, "rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    for channel in summary.channels.values():
        embedded = summary.schemas[channel.schema_id]
        if embedded.encoding == "jsonschema":
            assert json.loads(embedded.data) == JSON_SCHEMAS[channel.topic]
            parse_like_foxglove(json.loads(embedded.data), channel.topic)
    decoded = check_against_schemas(fixture_log)
    assert len(decoded["/lfbl/step"]) == 600 and len(decoded["/lfbl/episode"]) == 6


def test_the_checker_rejects_what_foxglove_rejects():
    with pytest.raises(AssertionError, match="without properties"):
        parse_like_foxglove(
            {"type": "object", "properties": {"lines": {"type": "array", "items": {"type": "object"}}}}
        )
    with pytest.raises(AssertionError, match="without typed items"):
        parse_like_foxglove({"type": "array"})


def _topics(path) -> tuple[set[str], set[str]]:
    """(declared, written): the topics a log has channels for, and those it has messages on."""
    with open(path, "rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    counts = summary.statistics.channel_message_counts
    declared = {c.topic for c in summary.channels.values()}
    return declared, {c.topic for c in summary.channels.values() if counts.get(c.id, 0) > 0}


ALWAYS = {"/lfbl/step", "/lfbl/episode", "/lfbl/pose", "/lfbl/path", "/lfbl/tf", "/lfbl/start", "/lfbl/loss"}


def test_a_log_declares_exactly_the_topics_it_writes(tmp_path, fixture_log):
    """The topic table, as data: which topics each kind of log fills; none is declared and left empty
    (format 2 declared all nine in every log; the CarRacing track scene was once never written)."""
    from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
    from collectors.collection.carracing import CarRacingCollectConfig, collect_carracing
    from lfbl_data.config import load_config

    planned = load_config(BicycleCollectConfig, overrides=['policy="planner"', "episodes=1"])
    racing = load_config(CarRacingCollectConfig, overrides=["episodes=1", "steps=30"])
    logs = {
        "bicycle, random v": (fixture_log, ALWAYS),
        "bicycle, planned": (
            collect_bicycle(planned, tmp_path / "p.mcap", progress=False)["path"],
            ALWAYS | {"/lfbl/reference", "/lfbl/plan"},
        ),
        "carracing": (
            collect_carracing(racing, tmp_path / "c.mcap", progress=False)["path"],
            ALWAYS | {"/lfbl/carracing", "/lfbl/track", "/lfbl/track/scene"},
        ),
    }
    for kind, (path, expected) in logs.items():
        assert _topics(path) == (expected, expected), kind
    collected = set(TOPICS) - {"/lfbl/measured"}  # written by lfbl-import (tests/test_cdr.py)
    assert set().union(*(expected for _, expected in logs.values())) == collected


def test_the_documented_log_table_is_the_one_the_schema_declares():
    from lfbl_data.schema import markdown_table
    from tests.helpers import ROOT

    assert markdown_table() in (ROOT / "docs" / "log-format.md").read_text(), "run python -m lfbl_data.schema"


def test_json_and_polars_schemas_come_from_the_same_declaration():
    from lfbl_data.schema import MESSAGES

    for message in MESSAGES:
        assert list(message.json_schema["properties"]) == list(message.polars_schema)
        if not message.cdr:
            assert JSON_SCHEMAS[message.topic] == message.json_schema


def _ros2_paths(message) -> set[str]:
    """Every plottable message path of a CDR message, as Foxglove names it (lower-case fields)."""
    from lfbl_data import cdr
    from lfbl_data.declare import ros2_field

    return {
        f"{message.topic}." + ".".join(ros2_field(part) for part in name.split("."))
        for name, _ in cdr.fields(message)
    }


def test_the_example_layout_shows_only_topics_and_fields_a_log_has():
    """examples/foxglove/lfbl-layout.json: every plotted path is a field of a CDR message (by its
    Foxglove name), every 3D topic is a scene or pose topic, and the camera follows the car's frame."""
    from lfbl_data.schema import MESSAGES
    from tests.helpers import ROOT

    layout = json.loads((ROOT / "examples" / "foxglove" / "lfbl-layout.json").read_text())
    paths = set().union(*(_ros2_paths(m) for m in MESSAGES if m.cdr))
    panels = layout["configById"]
    plotted = [p["value"] for key, panel in panels.items() if key.startswith("Plot!") for p in panel["paths"]]
    assert plotted and set(plotted) <= paths, set(plotted) - paths
    scene = panels["3D!lfbl"]
    shown = {TOPICS[t].name for t in scene["topics"]}
    assert shown <= {"foxglove.SceneUpdate", "foxglove.PoseInFrame"} and scene["followTf"] == "car"

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
