"""How the log's messages are declared: a :class:`Message` of :class:`Field`, :class:`Group` and
:class:`Points` members, and how a declaration renders as ROS 2 msg text, JSON Schema and polars types
(:mod:`lfbl_data.schema` declares the log's topics with them)."""

from __future__ import annotations

from dataclasses import dataclass

import polars as pl

ROS2_PACKAGE = "lfbl"
"""The package of lfbl's ROS 2 message types: ``lfbl/msg/Step``."""


@dataclass(frozen=True)
class Field:
    """One value of a message."""

    name: str
    kind: str = "number"
    """its JSON type: number, integer or boolean (in CDR: float64, int64, bool)"""
    unit: str = ""
    doc: str = ""
    required: bool = True
    """every message holds it (optional: only where the source measured it)"""


@dataclass(frozen=True)
class Group:
    """A named sub-object of fields (or of groups): ``x`` with ``p_x, p_y, psi, V, beta``."""

    name: str
    members: tuple[Field | Group, ...]
    doc: str = ""
    required: bool = True
    type: str = ""
    """its ROS 2 message type (``State``: ``lfbl/State``), for groups of CDR messages"""

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.members)


@dataclass(frozen=True)
class Points:
    """A list of (x, y) points, e.g. a track's centreline."""

    name: str
    unit: str = ""
    doc: str = ""


@dataclass(frozen=True)
class Message:
    """A topic's message, declared once."""

    topic: str
    title: str
    description: str
    rate: str
    """when the message is written (for the README's table)"""
    members: tuple[Field | Group | Points, ...]
    cdr: bool = False
    """written as a ROS 2 CDR message with a ros2msg schema (format 3's per-step topics); else JSON"""

    @property
    def ros2_name(self) -> str:
        """The ROS 2 type name, the schema name in a log: ``lfbl/msg/Step``."""
        return f"{ROS2_PACKAGE}/msg/{self.title.removeprefix('lfbl.')}"

    @property
    def ros2msg(self) -> str:
        """The ``ros2msg`` schema: this message's fields, then each group's type after a line of '='
        (the layout ROS 2 bags and Foxglove use); units and meanings as comments."""
        text, types = _ros2_fields(self.members), {}
        for member in self.members:
            if isinstance(member, Group):
                types.setdefault(member.type, _ros2_fields(member.members))
        for name, fields in types.items():
            text += f"{'=' * 80}\nMSG: {ROS2_PACKAGE}/{name}\n{fields}"
        return text

    @property
    def json_schema(self) -> dict:
        return {
            "title": self.title,
            "description": self.description,
            **_object(self.members),
        }

    @property
    def polars_schema(self) -> pl.Schema:
        return pl.Schema({m.name: _polars(m) for m in self.members})

    def group(self, name: str) -> Group:
        return next(m for m in self.members if isinstance(m, Group) and m.name == name)


_ROS2 = {"number": "float64", "integer": "int64", "boolean": "bool"}


def ros2_field(name: str) -> str:
    """A field's ROS 2 name: lower case, as ROS 2 requires (``x.V`` is ``/lfbl/step.x.v`` in Foxglove)."""
    return name.lower()


def _ros2_fields(members: tuple) -> str:
    assert len({ros2_field(m.name) for m in members}) == len(members), "ROS 2 names must stay distinct"
    lines = []
    for m in members:
        kind = f"{ROS2_PACKAGE}/{m.type}" if isinstance(m, Group) else _ROS2[m.kind]
        unit = f" [{m.unit}]" if getattr(m, "unit", "") else ""
        comment = f"{m.doc}{unit}".strip()
        lines.append(f"{kind} {ros2_field(m.name)}" + (f"  # {comment}" if comment else ""))
    return "\n".join(lines) + "\n"


def _json(member: Field | Group | Points) -> dict:
    if isinstance(member, Group):
        return {**_object(member.members), **({"description": member.doc} if member.doc else {})}
    if isinstance(member, Points):
        point = _object((Field("x", unit=member.unit), Field("y", unit=member.unit)))
        return {"type": "array", "items": point, "description": member.doc}
    described = f"{member.doc} [{member.unit}]" if member.unit else member.doc
    return {"type": member.kind, **({"description": described} if described else {})}


def _object(members: tuple) -> dict:
    return {
        "type": "object",
        "properties": {m.name: _json(m) for m in members},
        "required": [m.name for m in members if getattr(m, "required", True)],
    }


_POLARS = {"number": pl.Float64(), "integer": pl.Int64(), "boolean": pl.Boolean()}


def _polars(member: Field | Group | Points) -> pl.DataType:
    if isinstance(member, Group):
        return pl.Struct({m.name: _polars(m) for m in member.members})
    if isinstance(member, Points):
        return pl.List(pl.Struct({"x": pl.Float64(), "y": pl.Float64()}))
    return _POLARS[member.kind]


def fields_of(*specs: tuple[str, str, str]) -> tuple[Field, ...]:
    return tuple(Field(name, unit=unit, doc=doc) for name, unit, doc in specs)
