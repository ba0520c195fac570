"""The log contract: topic names, message fields and their JSON schemas.

One ``/lfbl/step`` message per plant step holds the whole step as named sub-objects with flat numeric
fields, so Foxglove can plot ``/lfbl/step.x.V`` and the reader turns one message into one frame row.
The letters follow DESIGN.md §3 but every quantity has its own name: the slip angle is ``x.beta``,
the slip-rate input is ``u.slip_rate``; the paper's drift b(x) and offset β(x) never appear in a log.
"""

from __future__ import annotations

import json

import polars as pl

from lfbl_data import foxglove

FORMAT_VERSION = "2"
"""Bumped when the layout or a field's meaning changes. 2: one chunk per episode, CRC'd metadata,
the CarRacing track's scene on its own topic."""
READABLE_VERSIONS = ("1", "2")
"""Formats this reader reads (format 1 differs only in ways the reader does not depend on)."""

STEP_TOPIC = "/lfbl/step"
EPISODE_TOPIC = "/lfbl/episode"
REFERENCE_TOPIC = "/lfbl/reference"
POSE_TOPIC = "/lfbl/pose"
PATH_TOPIC = "/lfbl/path"
PLAN_TOPIC = "/lfbl/plan"
CARRACING_TOPIC = "/lfbl/carracing"
TRACK_TOPIC = "/lfbl/track"
TRACK_SCENE_TOPIC = "/lfbl/track/scene"

STATE_FIELDS = ("p_x", "p_y", "psi", "V", "beta")
"""x: position [m], heading ψ [rad], speed V [m/s], slip angle β [rad]."""
INPUT_FIELDS = ("accel", "slip_rate")
"""u: commanded acceleration a [m/s²] (V̇ = a on the model) and slip rate β̇ [rad/s]."""
VIRTUAL_FIELDS = ("a_x", "a_y")
"""v: the virtual input, the output acceleration ÿ the linear reference asks for [m/s²]."""
OUTPUT_FIELDS = ("p_x", "p_y")
"""y: the position [m]."""
OUTPUT_RATE_FIELDS = ("v_x", "v_y")
"""ẏ: the velocity of the position [m/s]."""

STEP_GROUPS: dict[str, tuple[str, ...]] = {
    "x": STATE_FIELDS,
    "u": INPUT_FIELDS,
    "u_cmd": INPUT_FIELDS,
    "v": VIRTUAL_FIELDS,
    "y": OUTPUT_FIELDS,
    "ydot": OUTPUT_RATE_FIELDS,
}
"""Sub-objects of a step. ``u`` is what the plant received (after exploration noise and clipping);
``u_cmd`` is what the linearizing controller asked for, so the residual Δu = u − u_m(x, v) and the
effect of the limits can both be read from a log."""

STEP_SCALARS: dict[str, pl.DataType] = {
    "episode": pl.Int64(),
    "step": pl.Int64(),
    "t": pl.Float64(),
    "clipped": pl.Boolean(),
    "speed_guard": pl.Boolean(),
}
"""``clipped``: a limit changed u; ``speed_guard``: |V| was under the controller's speed floor."""

XI_FIELDS = ("p_x", "v_x", "p_y", "v_y")
"""ξ = (p_x, ṗ_x, p_y, ṗ_y), the state of the linear reference model."""

REFERENCE_GROUPS: dict[str, tuple[str, ...]] = {"xi_ref": XI_FIELDS, "v_ref": VIRTUAL_FIELDS}
"""A planner's reference at a step: ξ_ref,k and v_ref,k, on ``/lfbl/reference`` when a plan is followed."""

CARRACING_GROUPS: dict[str, tuple[str, ...]] = {
    "command": ("steer", "gas", "brake"),
    "extra": ("yaw_rate", "omega_fl", "omega_fr", "omega_rl", "omega_rr", "steer_angle", "on_road"),
}
"""CarRacing's raw command and the car state beyond x, on ``/lfbl/carracing`` every step."""

FINAL_GROUPS: dict[str, tuple[str, ...]] = {"x": STATE_FIELDS, "y": OUTPUT_FIELDS, "ydot": OUTPUT_RATE_FIELDS}
"""The state after an episode's last step, carried by its ``/lfbl/episode`` message."""


def _number_object(fields: tuple[str, ...]) -> dict:
    return {
        "type": "object",
        "properties": {f: {"type": "number"} for f in fields},
        "required": list(fields),
    }


STEP_SCHEMA = {
    "title": "lfbl.Step",
    "description": "One plant step: state, inputs and outputs before the step is applied.",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "t": {"type": "number", "description": "time since the episode's start [s]"},
        **{group: _number_object(fields) for group, fields in STEP_GROUPS.items()},
        "clipped": {"type": "boolean"},
        "speed_guard": {"type": "boolean"},
    },
    "required": [*STEP_SCALARS, *STEP_GROUPS],
}

EPISODE_SCHEMA = {
    "title": "lfbl.Episode",
    "description": "The end of an episode: how it ended and the state after its last step.",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "seed": {"type": "integer"},
        "steps": {"type": "integer"},
        "terminated": {"type": "boolean"},
        "truncated": {"type": "boolean"},
        "final": {
            "type": "object",
            "properties": {group: _number_object(fields) for group, fields in FINAL_GROUPS.items()},
        },
        "goal": {
            **_number_object(XI_FIELDS),
            "description": "ξ_ref,N, the end of the plan followed (absent without a plan)",
        },
    },
    "required": ["episode", "seed", "steps", "terminated", "truncated", "final"],
}

REFERENCE_SCHEMA = {
    "title": "lfbl.Reference",
    "description": "The planner's reference in force at a step.",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        **{group: _number_object(fields) for group, fields in REFERENCE_GROUPS.items()},
    },
    "required": ["episode", "step", *REFERENCE_GROUPS],
}

CARRACING_SCHEMA = {
    "title": "lfbl.CarRacing",
    "description": "CarRacing's raw command, the car beyond x, and the env's own reward at a step.",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        **{group: _number_object(fields) for group, fields in CARRACING_GROUPS.items()},
        "reward": {"type": "number"},
        "tiles": {"type": "integer", "description": "track tiles visited so far"},
    },
    "required": ["episode", "step", *CARRACING_GROUPS, "reward", "tiles"],
}

TRACK_SCHEMA = {
    "title": "lfbl.Track",
    "description": "A CarRacing track: its centreline in driving order and its half width.",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "half_width": {"type": "number"},
        "tiles": {"type": "integer"},
        "centerline": {"type": "array", "items": _number_object(("x", "y"))},
    },
    "required": ["episode", "half_width", "tiles", "centerline"],
}

# Foxglove well-known schemas (JSON encoding); the app recognises them by name.
POSE_SCHEMA = foxglove.schema_of("foxglove.PoseInFrame")
SCENE_SCHEMA = foxglove.schema_of("foxglove.SceneUpdate")

TOPIC_SCHEMAS: dict[str, dict] = {
    STEP_TOPIC: STEP_SCHEMA,
    EPISODE_TOPIC: EPISODE_SCHEMA,
    REFERENCE_TOPIC: REFERENCE_SCHEMA,
    POSE_TOPIC: POSE_SCHEMA,
    PATH_TOPIC: SCENE_SCHEMA,
    PLAN_TOPIC: SCENE_SCHEMA,
    CARRACING_TOPIC: CARRACING_SCHEMA,
    TRACK_TOPIC: TRACK_SCHEMA,
    TRACK_SCENE_TOPIC: SCENE_SCHEMA,
}
"""Every topic an lfbl log may hold, with its schema; the reader refuses any other."""

CHANNEL_IDS: dict[str, int] = {topic: i + 1 for i, topic in enumerate(TOPIC_SCHEMAS)}
"""Since format 2 the writer gives each topic this channel id, so a reader that lost the channel
records (they sit in the first episode's chunk) can still place every message of a later chunk."""


def schema_bytes(schema: dict) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


def step_polars_schema() -> pl.Schema:
    """The polars schema of a decoded ``/lfbl/step`` message, so parsing never has to guess types."""
    columns: dict[str, pl.DataType] = {k: v for k, v in STEP_SCALARS.items() if k in ("episode", "step", "t")}
    for group, fields in STEP_GROUPS.items():
        columns[group] = _float_struct(fields)
    columns["clipped"] = pl.Boolean()
    columns["speed_guard"] = pl.Boolean()
    return pl.Schema(columns)


def _float_struct(fields: tuple[str, ...]) -> pl.Struct:
    return pl.Struct({f: pl.Float64() for f in fields})


def episode_polars_schema() -> pl.Schema:
    final = pl.Struct({group: _float_struct(fields) for group, fields in FINAL_GROUPS.items()})
    return pl.Schema(
        {
            "episode": pl.Int64(),
            "seed": pl.Int64(),
            "steps": pl.Int64(),
            "terminated": pl.Boolean(),
            "truncated": pl.Boolean(),
            "final": final,
            "goal": _float_struct(XI_FIELDS),
        }
    )


def reference_polars_schema() -> pl.Schema:
    return pl.Schema(
        {
            "episode": pl.Int64(),
            "step": pl.Int64(),
            **{group: _float_struct(fields) for group, fields in REFERENCE_GROUPS.items()},
        }
    )


def carracing_polars_schema() -> pl.Schema:
    return pl.Schema(
        {
            "episode": pl.Int64(),
            "step": pl.Int64(),
            **{group: _float_struct(fields) for group, fields in CARRACING_GROUPS.items()},
            "reward": pl.Float64(),
            "tiles": pl.Int64(),
        }
    )


def track_polars_schema() -> pl.Schema:
    point = pl.Struct({"x": pl.Float64(), "y": pl.Float64()})
    return pl.Schema(
        {"episode": pl.Int64(), "half_width": pl.Float64(), "tiles": pl.Int64(), "centerline": pl.List(point)}
    )


def column(group: str, field: str) -> str:
    """Frame column name of a message field: the Foxglove message path without the topic (``x.V``)."""
    return f"{group}.{field}"


def columns(group: str) -> list[str]:
    """Frame columns of a message group (``x``, ``u``, ``xi_ref``, ...), in field order."""
    fields = {**FINAL_GROUPS, **REFERENCE_GROUPS, **CARRACING_GROUPS, **STEP_GROUPS}[group]
    return [column(group, f) for f in fields]
