"""The foxglove.* schemas lfbl embeds: equal to Foxglove's published ones (descriptions aside), and
parseable by the rules Foxglove's ``parseJsonSchema`` applies; every message validates against them."""

from __future__ import annotations

import json

import jsonschema
import pytest
from mcap.reader import SeekingReader

from lfbl_data import foxglove
from lfbl_data.schema import TOPIC_SCHEMAS
from tests.helpers import FIXTURES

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


@pytest.mark.parametrize("title", ["foxglove.SceneUpdate", "foxglove.PoseInFrame"])
def test_schema_equals_foxglove_published_one(title):
    published = json.loads((PUBLISHED / f"{title.removeprefix('foxglove.')}.json").read_text())
    assert structure(foxglove.schema_of(title)) == structure(published)


def test_every_embedded_schema_parses_and_every_message_validates(fixture_log):
    with open(fixture_log, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        embedded = {c.topic: json.loads(summary.schemas[c.schema_id].data) for c in summary.channels.values()}
        validators = {t: jsonschema.Draft7Validator(s) for t, s in embedded.items()}
        for topic, schema in embedded.items():
            assert schema == TOPIC_SCHEMAS[topic]
            parse_like_foxglove(schema, topic)
        for _, channel, message in reader.iter_messages():
            validators[channel.topic].validate(json.loads(message.data))


def test_the_checker_rejects_what_foxglove_rejects():
    with pytest.raises(AssertionError, match="without properties"):
        parse_like_foxglove(
            {"type": "object", "properties": {"lines": {"type": "array", "items": {"type": "object"}}}}
        )
    with pytest.raises(AssertionError, match="without typed items"):
        parse_like_foxglove({"type": "array"})


def _topics_written(path) -> set[str]:
    with open(path, "rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    counts = summary.statistics.channel_message_counts
    return {c.topic for c in summary.channels.values() if counts.get(c.id, 0) > 0}


ALWAYS = {"/lfbl/step", "/lfbl/episode", "/lfbl/pose", "/lfbl/path"}


def test_every_declared_topic_receives_messages_in_the_logs_that_declare_it(tmp_path, fixture_log):
    """The README's topic table, as data: which topics each kind of log fills (the CarRacing track
    scene was once declared and never written)."""
    from collectors.collect_bicycle import BicycleCollectConfig, collect_bicycle
    from collectors.collect_carracing import CarRacingCollectConfig, collect_carracing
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
    declared = set(TOPIC_SCHEMAS)
    for kind, (path, expected) in logs.items():
        assert _topics_written(path) == expected, kind
    assert set().union(*(expected for _, expected in logs.values())) == declared


def test_the_readme_log_table_is_the_one_the_schema_declares():
    from lfbl_data.schema import markdown_table
    from tests.helpers import ROOT

    assert markdown_table() in (ROOT / "README.md").read_text(), "run python -m lfbl_data.schema"


def test_json_and_polars_schemas_come_from_the_same_declaration():
    from lfbl_data.schema import MESSAGES

    for message in MESSAGES:
        assert list(message.json_schema["properties"]) == list(message.polars_schema)
        assert TOPIC_SCHEMAS[message.topic] == message.json_schema
