"""Format 3's per-step topics are ROS 2 CDR: checked against two decoders that are not lfbl's
(``rosbags``' CDR deserializer and ``mcap-ros2-support``), against ``rosbags``' serializer and message
parser, and against format 2's JSON logs of the same collection."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from polars.testing import assert_frame_equal
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from lfbl_data import cdr, declare, lfbl_loss, read_log, schema
from lfbl_data.records import LogFormatError
from tests.helpers import FIXTURES, check_against_schemas

CDR_MESSAGES = [m for m in schema.MESSAGES if m.cdr]


def typestore():
    store = get_typestore(Stores.EMPTY)
    for message in CDR_MESSAGES:
        store.register(get_types_from_msg(message.ros2msg, message.ros2_name))
    return store


def _flat(value, message: declare.Message) -> dict[str, object]:
    """A decoded message object as frame columns (``x.V`` from ``x.v``)."""
    row = {}
    for name, _ in cdr.fields(message):
        node = value
        for part in name.split("."):
            node = getattr(node, declare.ros2_field(part))
        row[name] = node
    return row


def decoded_by_rosbags(path) -> dict[str, pl.DataFrame]:
    """Every CDR topic of a log, deserialized by rosbags, as a frame of its fields."""
    store, rows = typestore(), {}
    with open(path, "rb") as f:
        for sch, channel, message in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
            if channel.message_encoding == "cdr" and not schema.is_raw_topic(channel.topic):
                spec = schema.MESSAGE_OF[channel.topic]
                value = store.deserialize_cdr(message.data, sch.name)
                rows.setdefault(channel.topic, []).append(_flat(value, spec))
    return {topic: pl.DataFrame(r) for topic, r in rows.items()}


def assert_rows_match_read_log(path) -> set[str]:
    """rosbags and mcap-ros2-support read every CDR message equal to read_log's row for it (the
    viewers' /lfbl/loss equal to lfbl_loss of read_log's frames). Returns the topics read, but the
    loss, which every log has."""
    log = read_log(path)
    steps = log.steps.with_columns(pl.Series("loss", lfbl_loss(log.steps, log.episodes, log.dt)))
    by_mcap_ros2 = check_against_schemas(path)
    topics = decoded_by_rosbags(path)
    for topic, decoded in topics.items():
        message = schema.MESSAGE_OF[topic]
        assert len(by_mcap_ros2[topic]) == decoded.height
        other = pl.DataFrame([_flat(v, message) for v in by_mcap_ros2[topic]])
        assert_frame_equal(other, decoded, check_exact=True)
        if topic == schema.MEASURED_TOPIC:
            signals = [c for c in decoded.columns if c not in ("episode", "step")]
            decoded = decoded.rename({c: f"measured.{c}" for c in signals})
            decoded = decoded.with_columns(pl.exclude("episode", "step").fill_nan(None))
        ours = steps.select(decoded.columns).join(decoded.select("episode", "step"), on=["episode", "step"])
        assert_frame_equal(ours, decoded, check_exact=True)
    assert topics[schema.LOSS_TOPIC].height == steps.height
    return set(topics) - {schema.LOSS_TOPIC}


def assert_raw_topics_match_lfbl(path) -> set[str]:
    """rosbags, under the ros2msg each raw topic embeds, reads every raw message equal to the columns
    lfbl decodes for it (``lfbl-import log``'s source), field by field through the source's names."""
    from lfbl_data.raw import RawLayout

    store, decoded, payloads = get_typestore(Stores.EMPTY), {}, {}
    with open(path, "rb") as f:
        for sch, channel, message in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
            if schema.is_raw_topic(channel.topic):
                if channel.topic not in payloads:
                    store.register(get_types_from_msg(sch.data.decode(), sch.name))
                    payloads[channel.topic] = (RawLayout.of_channel(channel.topic, channel.metadata), [])
                payloads[channel.topic][1].append(message.data)
                decoded.setdefault(channel.topic, []).append(store.deserialize_cdr(message.data, sch.name))
    for topic, (layout, data) in payloads.items():
        columns = layout.decode(data)
        for source, name, width in zip(layout.paths, layout.names, layout.widths, strict=True):
            values = []
            for value in decoded[topic]:
                for part in name.split("."):
                    value = getattr(value, part)
                values.append([getattr(value, k) for k in "xyzw"] if width == 4 else value)
            np.testing.assert_array_equal(np.asarray(values), columns[source])
    return set(payloads)


def test_rosbags_parses_every_definition_and_serializes_the_same_bytes():
    store = typestore()
    rng = np.random.default_rng(0)
    for message in CDR_MESSAGES:
        values = {}
        for member in message.members:
            width = len(member.members) if isinstance(member, declare.Group) else None
            kind = member.members[0].kind if width else member.kind
            draw = {
                "number": lambda shape: rng.normal(size=shape),
                "integer": lambda shape: rng.integers(-(2**40), 2**40, size=shape),
                "boolean": lambda shape: rng.random(size=shape) < 0.5,
            }[kind]
            values[member.name] = draw((3, width) if width else 3)
        payloads = cdr.encode(message, values)
        for payload in payloads:
            decoded = store.deserialize_cdr(payload, message.ros2_name)
            assert store.serialize_cdr(decoded, message.ros2_name).tobytes() == payload, message.topic
        assert cdr.layout(message).itemsize == len(payloads[0])


def test_bicycle_steps_and_references_decode_equal_by_two_other_readers(tmp_path, fixture_log):
    from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
    from lfbl_data.config import load_config

    assert assert_rows_match_read_log(fixture_log) == {schema.STEP_TOPIC}
    assert read_log(fixture_log).run.units == "SI: lengths in m, time in s, angles in rad"
    planned = load_config(BicycleCollectConfig, overrides=['policy="planner"', "episodes=2", "steps=80"])
    path = collect_bicycle(planned, tmp_path / "planned.mcap", progress=False)["path"]
    assert assert_rows_match_read_log(path) == {schema.STEP_TOPIC, schema.REFERENCE_TOPIC}


def test_carracing_steps_decode_equal_by_two_other_readers(tmp_path):
    from collectors.collection.carracing import CarRacingCollectConfig, collect_carracing
    from lfbl_data.config import load_config

    config = load_config(CarRacingCollectConfig, overrides=["episodes=1", "steps=40"])
    path = collect_carracing(config, tmp_path / "c.mcap", progress=False)["path"]
    assert assert_rows_match_read_log(path) == {schema.STEP_TOPIC, schema.CARRACING_TOPIC}
    assert read_log(path).run.units.startswith("CarRacing's own: lengths in its world units (not m")


def test_format_2_and_format_3_of_one_collection_read_to_the_same_frames(fixture_log):
    old, new = read_log(FIXTURES / "bicycle_small_format2.mcap"), read_log(fixture_log)
    assert (old.metadata["lfbl.format"]["version"], new.metadata["lfbl.format"]["version"]) == ("2", "3")
    assert_frame_equal(old.steps, new.steps, check_exact=True)
    assert_frame_equal(old.episodes, new.episodes, check_exact=True)
    assert old.metadata["lfbl.run"] == {k: v for k, v in new.metadata["lfbl.run"].items() if k != "units"}
    assert new.steps.select(pl.col("^measured\\..*$").is_null().all()).row(0) == (True,) * 14


def _foreign(path, payload: bytes, encoding: str = "cdr", name: str = "lfbl/msg/Step") -> None:
    """An MCAP file whose /lfbl/step messages another program wrote."""
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        writer.add_metadata("lfbl.format", {"version": "3"})
        schema_id = writer.register_schema(name, "ros2msg", schema.STEP_MESSAGE.ros2msg.encode())
        channel = writer.register_channel(schema.STEP_TOPIC, encoding, schema_id)
        writer.add_message(channel, 0, payload, 0)
        writer.finish()


@pytest.mark.parametrize(
    ("payload", "encoding", "name", "says"),
    [
        (
            cdr.HEADER + bytes(100),
            "cdr",
            "lfbl/msg/Step",
            "messages of 104 bytes where lfbl/msg/Step has 150",
        ),
        (b"\x00\x00\x00\x00" + bytes(146), "cdr", "lfbl/msg/Step", "not little-endian plain CDR"),
        (cdr.HEADER + bytes(146), "cdr", "my_pkg/msg/Step", "has schema 'my_pkg/msg/Step' (cdr) where"),
        (cdr.HEADER + bytes(146), "protobuf", "lfbl/msg/Step", "(protobuf) where"),
    ],
)
def test_another_programs_step_messages_are_refused_in_one_line(tmp_path, payload, encoding, name, says):
    _foreign(tmp_path / "f.mcap", payload, encoding, name)
    with pytest.raises(LogFormatError, match=r"^[^\n]*$") as err:
        read_log(tmp_path / "f.mcap")
    assert says in str(err.value) and str(tmp_path / "f.mcap") in str(err.value)


def test_the_layout_follows_cdr_alignment():
    layout = cdr.layout(schema.STEP_MESSAGE)
    assert layout.fields["episode"][1] == 4 and layout.fields["x.V"][1] == 4 + 8 * 6
    assert layout.itemsize == 4 + 8 * 18 + 2 == 150  # 18 float64/int64, two bools, no tail padding
    assert cdr.layout(schema.MEASURED_MESSAGE).itemsize == 4 + 8 * 16
