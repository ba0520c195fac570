"""The log contract: one table per message, from which everything else is generated.

Each topic's message is declared once below, as :class:`Message` of :class:`Field` (name, type, unit,
meaning) and :class:`Group` (a named sub-message of fields). From that one declaration come the
schema embedded in every log (ROS 2 ``ros2msg`` text for the per-step topics, :attr:`Message.ros2msg`,
whose messages are CDR; JSON schema for the rest, :attr:`Message.json_schema`), the numpy layout of a
CDR message (:mod:`lfbl_data.cdr`), the polars schema of the JSON topics and of format 1–2 logs, the
field tuples the writer fills from an ``EpisodeBatch`` (``STEP_GROUPS`` and the like) and the log
table of docs/log-format.md (:func:`markdown_table`, checked by a test). One ``/lfbl/step`` message
per plant step holds the whole step as named groups of flat numeric fields, so Foxglove plots
``/lfbl/step.x.V`` and the reader turns one message into one row.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import polars as pl

from lfbl_data import foxglove
from lfbl_data.declare import ROS2_PACKAGE, Field, Group, Message, Points, fields_of

FORMAT_VERSION = "3"
"""Bumped when the layout or a field's meaning changes. 2: one chunk per episode, CRC'd metadata,
the CarRacing track's scene on its own topic. 3: the per-step topics as ROS 2 CDR (ros2msg schemas),
a recorded car's measured signals on ``/lfbl/measured``, channels only for the topics a log writes."""
READABLE_VERSIONS = ("1", "2", "3")
"""Formats this reader reads (format 1 differs from 2 only in ways the reader does not depend on)."""

STEP_TOPIC = "/lfbl/step"
EPISODE_TOPIC = "/lfbl/episode"
REFERENCE_TOPIC = "/lfbl/reference"
POSE_TOPIC = "/lfbl/pose"
PATH_TOPIC = "/lfbl/path"
PLAN_TOPIC = "/lfbl/plan"
CARRACING_TOPIC = "/lfbl/carracing"
MEASURED_TOPIC = "/lfbl/measured"
TRACK_TOPIC = "/lfbl/track"
TRACK_SCENE_TOPIC = "/lfbl/track/scene"
TF_TOPIC = "/lfbl/tf"
START_TOPIC = "/lfbl/start"
LOSS_TOPIC = "/lfbl/loss"
RAW_PREFIX = "/lfbl/raw"
RAW_TITLE = "lfbl.Raw"

STATE = fields_of(
    ("p_x", "m", "position x"),
    ("p_y", "m", "position y"),
    ("psi", "rad", "heading ψ"),
    ("V", "m/s", "speed"),
    ("beta", "rad", "slip angle β"),
)
INPUT = fields_of(
    ("accel", "m/s²", "acceleration a (V̇ = a on the model)"), ("slip_rate", "rad/s", "slip rate β̇")
)
VIRTUAL = fields_of(("a_x", "m/s²", "output acceleration x"), ("a_y", "m/s²", "output acceleration y"))
OUTPUT = fields_of(("p_x", "m", "position x"), ("p_y", "m", "position y"))
OUTPUT_RATE = fields_of(("v_x", "m/s", "velocity x"), ("v_y", "m/s", "velocity y"))
XI = fields_of(
    ("p_x", "m", "position x"),
    ("v_x", "m/s", "velocity x"),
    ("p_y", "m", "position y"),
    ("v_y", "m/s", "velocity y"),
)
MEASURED = tuple(
    Field(name, unit=unit, doc=doc, required=False)
    for name, unit, doc in (
        ("yaw_rate", "rad/s", "yaw rate ψ̇ (measured, or the heading's rate)"),
        ("lateral_velocity", "m/s", "body-frame lateral velocity at the reference point"),
        ("beta_velocity", "rad", "slip angle from the measured velocities, atan(v_y / v_x)"),
        ("beta_steering", "rad", "kinematic slip angle from the steering, atan(l_r / (l_f + l_r) · tan δ)"),
        ("steering", "rad", "front-wheel angle δ"),
        (
            "prev_accel",
            "m/s²",
            "the previous step's applied acceleration (this step's at an episode's start)",
        ),
        ("prev_slip_rate", "rad/s", "the previous step's applied slip rate"),
        ("accel_x", "m/s²", "measured longitudinal acceleration (body frame)"),
        ("accel_y", "m/s²", "measured lateral acceleration (body frame)"),
        ("roll", "rad", "roll angle"),
        ("wheel_fl", "m/s", "front-left wheel speed"),
        ("wheel_fr", "m/s", "front-right wheel speed"),
        ("wheel_rl", "m/s", "rear-left wheel speed"),
        ("wheel_rr", "m/s", "rear-right wheel speed"),
    )
)
"""What a recorded car measured beyond x, on the grid (lfbl-import; the first seven are always
written, the rest where the mapping names them); learners take them as features."""
EPISODE, STEP = (
    Field("episode", "integer", doc="episode number"),
    Field("step", "integer", doc="step in the episode"),
)

STEP_MESSAGE = Message(
    STEP_TOPIC,
    "lfbl.Step",
    "One plant step: state, inputs and outputs before the step is applied.",
    "every step",
    (
        EPISODE,
        STEP,
        Field("t", unit="s", doc="time since the episode's start"),
        Group(
            "x",
            STATE,
            "the state x; for CarRacing the model's state at the hull's centre of mass, in CarRacing's "
            "own units (the run record's units)",
            type="State",
        ),
        Group("u", INPUT, "the input the plant received, after exploration noise and clipping", type="Input"),
        Group("u_cmd", INPUT, "the input the linearizing controller asked for", type="Input"),
        Group(
            "v",
            VIRTUAL,
            "the virtual input v: the output acceleration the linear reference asks for",
            type="Virtual",
        ),
        Group("y", OUTPUT, "the output y: the position", type="Output"),
        Group("ydot", OUTPUT_RATE, "ẏ: the velocity of the position", type="OutputRate"),
        Field("clipped", "boolean", doc="a limit changed u"),
        Field("speed_guard", "boolean", doc="|V| was under the controller's speed floor"),
    ),
    cdr=True,
)
MEASURED_MESSAGE = Message(
    MEASURED_TOPIC,
    "lfbl.Measured",
    "What a recorded car measured beyond x at a step (NaN: not measured there).",
    "every step (lfbl-import)",
    (EPISODE, STEP, *MEASURED),
    cdr=True,
)
"""Format 3 keeps a recorded car's signals on a topic of their own (format 1–2: the step's optional
``measured`` group), so a collected log's steps carry no empty fields."""
EPISODE_MESSAGE = Message(
    EPISODE_TOPIC,
    "lfbl.Episode",
    "The end of an episode: how it ended and the state after its last step.",
    "episode end",
    (
        EPISODE,
        Field("seed", "integer", doc="the episode's seed (replays it)"),
        Field("steps", "integer", doc="steps recorded"),
        Field("terminated", "boolean", doc="the plant's bounds (or the lap) ended it"),
        Field("truncated", "boolean", doc="the step limit ended it"),
        Group(
            "final",
            (Group("x", STATE), Group("y", OUTPUT), Group("ydot", OUTPUT_RATE)),
            "the state after the last step",
        ),
        Group("goal", XI, "ξ_ref,N, the end of the plan followed; absent without a plan", required=False),
    ),
)
REFERENCE_MESSAGE = Message(
    REFERENCE_TOPIC,
    "lfbl.Reference",
    "The planner's reference in force at a step.",
    "every step, when a plan is followed",
    (
        EPISODE,
        STEP,
        Group("xi_ref", XI, "ξ_ref,k", type="Xi"),
        Group("v_ref", VIRTUAL, "v_ref,k", type="Virtual"),
    ),
    cdr=True,
)
CARRACING_MESSAGE = Message(
    CARRACING_TOPIC,
    "lfbl.CarRacing",
    "CarRacing's raw command, the car beyond x, and the env's own reward at a step.",
    "every step (CarRacing)",
    (
        EPISODE,
        STEP,
        Group(
            "command",
            fields_of(("steer", "", "−1 (left) … 1"), ("gas", "", "0 … 1"), ("brake", "", "0 … 1")),
            "the command sent to the env",
            type="Command",
        ),
        Group(
            "extra",
            fields_of(
                ("yaw_rate", "rad/s", "the hull's yaw rate"),
                ("omega_fl", "rad/s", "wheel speed, front left"),
                ("omega_fr", "rad/s", "wheel speed, front right"),
                ("omega_rl", "rad/s", "wheel speed, rear left"),
                ("omega_rr", "rad/s", "wheel speed, rear right"),
                ("steer_angle", "rad", "the front wheels' joint angle"),
                ("on_road", "", "fraction of wheels on road tiles"),
            ),
            "the car beyond x",
            type="CarRacingExtra",
        ),
        Field("reward", doc="the env's reward for the step"),
        Field("tiles", "integer", doc="track tiles visited so far"),
        Field("recovering", "boolean", doc="the stack was recovering from a spin, not following a plan"),
    ),
    cdr=True,
)
TRACK_MESSAGE = Message(
    TRACK_TOPIC,
    "lfbl.Track",
    "A CarRacing track: its centreline in driving order and its half width.",
    "episode start (CarRacing)",
    (
        EPISODE,
        Field("half_width", unit="units", doc="the road's half width"),
        Field("tiles", "integer", doc="tiles on the track"),
        Points("centerline", "units", "the centreline in driving order"),
    ),
)
LOSS_MESSAGE = Message(
    LOSS_TOPIC,
    "lfbl.Loss",
    "The step's discrete LFBL loss, written for viewers (lfbl recomputes it from the steps).",
    "every step",
    (
        EPISODE,
        STEP,
        Field(
            "loss",
            doc="ℓ_k = ‖B̄ v_k − H_k‖², H_k = ξ_{k+1} − Ā ξ_k: the step against the linear reference's",
        ),
    ),
    cdr=True,
)
"""Since format 3 (its later logs): what Foxglove plots as the step loss; the reader skips it and
``lfbl_data.lfbl_loss`` computes the same numbers from the steps."""

MESSAGES = (
    STEP_MESSAGE,
    EPISODE_MESSAGE,
    REFERENCE_MESSAGE,
    CARRACING_MESSAGE,
    TRACK_MESSAGE,
    MEASURED_MESSAGE,
    LOSS_MESSAGE,
)
MESSAGE_OF = {m.topic: m for m in MESSAGES}
FOXGLOVE_TOPICS = {
    POSE_TOPIC: ("foxglove.PoseInFrame", "5 Hz (every pose_every steps)", "the car in frame `world`"),
    PATH_TOPIC: (
        "foxglove.SceneUpdate",
        "episode end",
        "the driven path as a line strip (blue; each episode's replaces the last)",
    ),
    PLAN_TOPIC: (
        "foxglove.SceneUpdate",
        "episode end, when a plan is followed",
        "the plan as a line strip (orange)",
    ),
    TRACK_SCENE_TOPIC: (
        "foxglove.SceneUpdate",
        "episode start (CarRacing)",
        "the road at its true width (grey), its edges and centreline",
    ),
    TF_TOPIC: (
        "foxglove.FrameTransform",
        "with each pose",
        "frame `car` in frame `world` (a camera can follow it)",
    ),
    START_TOPIC: (
        "foxglove.SceneUpdate",
        "episode start",
        "a marker and the episode's number where it starts",
    ),
}
"""Topics of Foxglove's own types (their schemas: :mod:`lfbl_data.foxglove`)."""
VIEW_TOPICS = {*FOXGLOVE_TOPICS, LOSS_TOPIC}
"""Topics written for viewers, which the reader skips."""


@dataclass(frozen=True)
class TopicSchema:
    """How format 3 writes a topic: its schema record and its messages' encoding."""

    name: str
    encoding: str
    """the schema's encoding: ros2msg or jsonschema"""
    data: bytes
    message_encoding: str
    """cdr or json"""


def schema_bytes(schema: dict) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


def _topic_schema(topic: str) -> TopicSchema:
    message = MESSAGE_OF.get(topic)
    if message is not None and message.cdr:
        return TopicSchema(message.ros2_name, "ros2msg", message.ros2msg.encode(), "cdr")
    json_schema = message.json_schema if message else foxglove.schema_of(FOXGLOVE_TOPICS[topic][0])
    return TopicSchema(json_schema["title"], "jsonschema", schema_bytes(json_schema), "json")


_ORDER = (STEP_TOPIC, EPISODE_TOPIC, REFERENCE_TOPIC, POSE_TOPIC, PATH_TOPIC, PLAN_TOPIC)
TOPICS: dict[str, TopicSchema] = {
    topic: _topic_schema(topic)
    for topic in (
        *_ORDER,
        CARRACING_TOPIC,
        TRACK_TOPIC,
        TRACK_SCENE_TOPIC,
        MEASURED_TOPIC,
        TF_TOPIC,
        START_TOPIC,
        LOSS_TOPIC,
    )
}
"""Every topic an lfbl log may hold, with its schema, in channel order; the reader refuses any other
(but a recorded source's raw topics)."""
JSON_SCHEMAS: dict[str, dict] = {
    topic: json.loads(spec.data) for topic, spec in TOPICS.items() if spec.encoding == "jsonschema"
}
"""The JSON schemas of the topics written as JSON (the Foxglove scene and pose, an episode's end, a
track)."""
LEGACY_TITLES: dict[str, str] = {
    m.topic: m.title for m in MESSAGES if m.topic not in (MEASURED_TOPIC, LOSS_TOPIC)
}
"""Formats 1–2 wrote every lfbl topic as JSON, its schema named by the message's title."""

CHANNEL_IDS: dict[str, int] = {topic: i + 1 for i, topic in enumerate(TOPICS)}
"""Since format 2 the writer gives each topic this channel id, so a reader that lost the channel
records (they sit in the chunk of the topic's first message) can still place every message of a later
chunk."""
TOPIC_OF_CHANNEL: dict[int, str] = {i: topic for topic, i in CHANNEL_IDS.items()}
RAW_CHANNELS = max(CHANNEL_IDS.values()) + 1
"""The first channel id of a recorded source's raw topics."""

STEP_GROUPS: dict[str, tuple[str, ...]] = {
    m.name: m.names for m in STEP_MESSAGE.members if isinstance(m, Group) and m.required
}
"""The groups every step has and their fields, as the writer fills them from an ``EpisodeBatch``."""
MEASURED_GROUPS = {"measured": tuple(f.name for f in MEASURED)}
"""A recorded car's measured signals (format 3: ``/lfbl/measured``; 1–2: the step's ``measured`` group)."""
REFERENCE_GROUPS = {m.name: m.names for m in REFERENCE_MESSAGE.members if isinstance(m, Group)}
CARRACING_GROUPS = {m.name: m.names for m in CARRACING_MESSAGE.members if isinstance(m, Group)}
FINAL_GROUPS = {g.name: g.names for g in EPISODE_MESSAGE.group("final").members}
STATE_FIELDS, VIRTUAL_FIELDS, XI_FIELDS = STEP_GROUPS["x"], STEP_GROUPS["v"], REFERENCE_GROUPS["xi_ref"]


def raw_topic(name: str) -> str:
    """The topic an imported log keeps a source's raw values on: ``/lfbl/raw/odom``, ``/lfbl/raw/csv``."""
    return f"{RAW_PREFIX}/{name.strip('/')}"


def is_raw_topic(topic: str) -> bool:
    return topic.startswith(RAW_PREFIX + "/")


def is_raw_title(title: str) -> bool:
    """A raw topic's schema name: ``lfbl/msg/RawOdom`` (CDR, :mod:`lfbl_data.raw`); before, JSON named
    ``lfbl.Raw.odom`` (format 3's first logs) or ``lfbl.Raw`` (formats 1–2)."""
    return title.startswith((f"{ROS2_PACKAGE}/msg/Raw", RAW_TITLE))


def legacy_step_polars_schema() -> pl.Schema:
    """The polars schema of a format 1–2 ``/lfbl/step`` JSON message (with its optional ``measured``
    group), so parsing never has to guess types."""
    fields = dict(STEP_MESSAGE.polars_schema)
    tail = {name: fields.pop(name) for name in ("clipped", "speed_guard")}
    measured = pl.Struct({name: pl.Float64() for name in MEASURED_GROUPS["measured"]})
    return pl.Schema({**fields, "measured": measured, **tail})


def episode_polars_schema() -> pl.Schema:
    return EPISODE_MESSAGE.polars_schema


def reference_polars_schema() -> pl.Schema:
    return REFERENCE_MESSAGE.polars_schema


def carracing_polars_schema() -> pl.Schema:
    return CARRACING_MESSAGE.polars_schema


def track_polars_schema() -> pl.Schema:
    return TRACK_MESSAGE.polars_schema


def column(group: str, field: str) -> str:
    """Frame column name of a message field: the Foxglove message path without the topic (``x.V``)."""
    return f"{group}.{field}"


def columns(group: str) -> list[str]:
    """Frame columns of a message group (``x``, ``u``, ``xi_ref``, ...), in field order."""
    fields = {**FINAL_GROUPS, **REFERENCE_GROUPS, **CARRACING_GROUPS, **MEASURED_GROUPS, **STEP_GROUPS}[group]
    return [column(group, f) for f in fields]


def _content(member: Field | Group | Points, described: bool = False) -> str:
    if isinstance(member, Group):
        inner = ", ".join(_content(m) for m in member.members)
        doc = f" ({member.doc})" if described and member.doc else ""
        return f"`{member.name}`{doc}: {{{inner}}}"
    unit = f" [{member.unit}]" if member.unit else ""
    return f"{member.name}{unit}"


def markdown_table() -> str:
    """docs/log-format.md's table, generated from the declarations above (a test keeps them equal)."""
    rows = ["| topic | schema (encoding) | rate | content |", "| --- | --- | --- | --- |"]
    for topic, spec in TOPICS.items():
        message = MESSAGE_OF.get(topic)
        if message is None:
            _, rate, content = FOXGLOVE_TOPICS[topic]
        else:
            rate = message.rate
            content = "; ".join(
                _content(m, described=True) if isinstance(m, Group) else f"`{_content(m)}`"
                for m in message.members
            )
        rows.append(f"| `{topic}` | `{spec.name}` ({spec.message_encoding}) | {rate} | {content} |")
    return "\n".join(rows)


if __name__ == "__main__":  # python -m lfbl_data.schema: docs/log-format.md's table
    print(markdown_table())
