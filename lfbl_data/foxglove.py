"""Foxglove's well-known message types that lfbl logs carry, as JSON schemas.

Foxglove recognises a channel by its schema name (``foxglove.SceneUpdate``) and builds its message
tree from the schema itself, so the embedded schema must declare every property, enum and ``required``
list that Foxglove publishes for the type (its parser throws on an object without ``properties`` or an
array of objects without typed items). The declarations below follow Foxglove's published types field
for field; ``tests/test_foxglove.py`` checks them against Foxglove's own JSON schema files.

A field's kind is a JSON type (``number``, ``integer``, ``boolean``, ``string``), ``index`` (an integer
≥ 0), another type's title, ``[KIND]`` for an array, or an :class:`Enum`.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Enum:
    title: str
    values: tuple[tuple[str, int], ...]


_POSED = (("pose", "foxglove.Pose"),)
_SIZED = (*_POSED, ("size", "foxglove.Vector3"))
_COLORED = (("color", "foxglove.Color"),)
_XYZ = (("x", "number"), ("y", "number"), ("z", "number"))

TYPES: dict[str, tuple[tuple[str, str | Enum], ...]] = {
    "time": (("sec", "integer"), ("nsec", "integer")),
    "duration": (("sec", "integer"), ("nsec", "integer")),
    "foxglove.Vector3": _XYZ,
    "foxglove.Point3": _XYZ,
    "foxglove.Quaternion": (*_XYZ, ("w", "number")),
    "foxglove.Pose": (("position", "foxglove.Vector3"), ("orientation", "foxglove.Quaternion")),
    "foxglove.Color": (("r", "number"), ("g", "number"), ("b", "number"), ("a", "number")),
    "foxglove.KeyValuePair": (("key", "string"), ("value", "string")),
    "foxglove.PoseInFrame": (("timestamp", "time"), ("frame_id", "string"), *_POSED),
    "foxglove.FrameTransform": (
        ("timestamp", "time"),
        ("parent_frame_id", "string"),
        ("child_frame_id", "string"),
        ("translation", "foxglove.Vector3"),
        ("rotation", "foxglove.Quaternion"),
    ),
    "foxglove.SceneEntityDeletion": (
        ("timestamp", "time"),
        ("type", Enum("foxglove.SceneEntityDeletionType", (("MATCHING_ID", 0), ("ALL", 1)))),
        ("id", "string"),
    ),
    "foxglove.ArrowPrimitive": (
        *_POSED,
        ("shaft_length", "number"),
        ("shaft_diameter", "number"),
        ("head_length", "number"),
        ("head_diameter", "number"),
        *_COLORED,
    ),
    "foxglove.CubePrimitive": (*_SIZED, *_COLORED),
    "foxglove.SpherePrimitive": (*_SIZED, *_COLORED),
    "foxglove.CylinderPrimitive": (*_SIZED, ("bottom_scale", "number"), ("top_scale", "number"), *_COLORED),
    "foxglove.LinePrimitive": (
        ("type", Enum("foxglove.LineType", (("LINE_STRIP", 0), ("LINE_LOOP", 1), ("LINE_LIST", 2)))),
        *_POSED,
        ("thickness", "number"),
        ("scale_invariant", "boolean"),
        ("points", "[foxglove.Point3]"),
        *_COLORED,
        ("colors", "[foxglove.Color]"),
        ("indices", "[index]"),
    ),
    "foxglove.TriangleListPrimitive": (
        *_POSED,
        ("points", "[foxglove.Point3]"),
        *_COLORED,
        ("colors", "[foxglove.Color]"),
        ("indices", "[index]"),
    ),
    "foxglove.TextPrimitive": (
        *_POSED,
        ("billboard", "boolean"),
        ("font_size", "number"),
        ("scale_invariant", "boolean"),
        *_COLORED,
        ("text", "string"),
    ),
    "foxglove.ModelPrimitive": (
        *_POSED,
        ("scale", "foxglove.Vector3"),
        *_COLORED,
        ("override_color", "boolean"),
        ("url", "string"),
        ("media_type", "string"),
        ("data", "string"),
    ),
    "foxglove.SceneEntity": (
        ("timestamp", "time"),
        ("frame_id", "string"),
        ("id", "string"),
        ("lifetime", "duration"),
        ("frame_locked", "boolean"),
        ("metadata", "[foxglove.KeyValuePair]"),
        ("arrows", "[foxglove.ArrowPrimitive]"),
        ("cubes", "[foxglove.CubePrimitive]"),
        ("spheres", "[foxglove.SpherePrimitive]"),
        ("cylinders", "[foxglove.CylinderPrimitive]"),
        ("lines", "[foxglove.LinePrimitive]"),
        ("triangles", "[foxglove.TriangleListPrimitive]"),
        ("texts", "[foxglove.TextPrimitive]"),
        ("models", "[foxglove.ModelPrimitive]"),
    ),
    "foxglove.SceneUpdate": (
        ("deletions", "[foxglove.SceneEntityDeletion]"),
        ("entities", "[foxglove.SceneEntity]"),
    ),
}
"""Every type reachable from the three lfbl writes (``PoseInFrame``, ``FrameTransform``, ``SceneUpdate``)."""

_NSEC = {"minimum": 0, "maximum": 999_999_999}
_BOUNDS = {("time", "sec"): {"minimum": 0}, ("time", "nsec"): _NSEC, ("duration", "nsec"): _NSEC}
_PRIMITIVES = ("number", "integer", "boolean", "string")
_INDEX = {"type": "integer", "minimum": 0}
"""``index``: a point index, an integer ≥ 0."""
_UNCHECKED = ("time", "duration")
"""Foxglove declares no ``required`` list for its time types (both fields are still always written)."""
_EXTRA = {("foxglove.ModelPrimitive", "data"): {"contentEncoding": "base64"}}


def _kind(owner: str, name: str, kind: str | Enum) -> dict:
    if isinstance(kind, Enum):
        return {"title": kind.title, "oneOf": [{"title": t, "const": c} for t, c in kind.values]}
    if kind == "index":
        return dict(_INDEX)
    if kind.startswith("["):
        return {"type": "array", "items": _kind(owner, name, kind[1:-1])}
    if kind in _PRIMITIVES:
        return {"type": kind, **_BOUNDS.get((owner, name), {}), **_EXTRA.get((owner, name), {})}
    return schema_of(kind)


def schema_of(title: str) -> dict:
    """The complete JSON schema of a Foxglove type, every nested type written out in place."""
    fields = TYPES[title]
    node = {
        "title": title,
        "type": "object",
        "properties": {name: _kind(title, name, kind) for name, kind in fields},
    }
    if title not in _UNCHECKED:
        node["required"] = [name for name, _ in fields]
    return node
