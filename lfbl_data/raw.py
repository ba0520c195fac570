"""A recorded source's raw values as ROS 2 CDR messages (``/lfbl/raw/odom``, ``/lfbl/raw/csv``).

An import keeps every number its source held, so ``lfbl-import log`` can map a field the first import
did not. A source's field names are its own (a CSV's ``vx(m/s)``, a bag's ``twist.twist.linear.x``);
ROS 2 wants lower-case field names of letters, digits and single underscores, so each dotted part
becomes one (``vx(m/s)`` → ``vx_m_s``; a bag's paths stay as they are) and the channel's metadata
keeps the source's names in the message's order, the map back. Every value is a float64 (a quaternion
is a nested ``x, y, z, w``; an empty CSV cell is NaN), so a message is one numpy record, as in
:mod:`lfbl_data.cdr`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

import numpy as np

from lfbl_data.cdr import HEADER, HEADER_WORD, CdrError, payloads_of, records_of
from lfbl_data.declare import ROS2_PACKAGE
from lfbl_data.schema import RAW_PREFIX

FIELDS_KEY = "lfbl.fields"
"""The channel metadata key holding ``[[source name, width], ...]`` in the message's order."""
TYPE_PREFIX = f"{ROS2_PACKAGE}/msg/Raw"
_QUATERNION = ("x", "y", "z", "w")
_HEADER_FIELD = "_cdr_header"  # no ROS 2 field name begins with "_"


def ros2_name(part: str) -> str:
    """One dotted part of a source's field name as a ROS 2 field name: ``vx(m/s)`` → ``vx_m_s``."""
    name = re.sub(r"[^a-z0-9]+", "_", part.lower()).strip("_")
    return name if name[:1].isalpha() else f"f_{name}".rstrip("_")


def _camel(text: str) -> str:
    return "".join(p.capitalize() for p in re.split(r"[^A-Za-z0-9]+", text) if p)


@dataclass(frozen=True)
class RawLayout:
    """One raw topic's message: the source's field names and widths (1, or 4 for a quaternion) in the
    message's order, and their ROS 2 paths."""

    source: str
    """``odom`` for a bag's ``/odom``, ``csv`` for a CSV's columns"""
    paths: tuple[str, ...]
    widths: tuple[int, ...]
    names: tuple[str, ...]
    """each field's ROS 2 dotted path (``vx_m_s``, ``twist.twist.linear.x``)"""

    @classmethod
    def of(cls, source: str, columns: dict[str, np.ndarray]) -> RawLayout:
        """The layout of a source's columns: fields that share a parent are kept together (CDR nests
        them), in the order the columns first name each parent."""
        tree: dict = {}
        for path, column in columns.items():
            node, *parents, leaf = [tree, *map(ros2_name, path.split("."))]
            for part in parents:
                part = _free(node, part, group=True)
                node = node.setdefault(part, {})
            node[_free(node, leaf, group=False)] = (path, np.ndim(column) == 2)
        flat = list(_leaves(tree, ""))
        return cls(
            source,
            tuple(path for _, (path, _) in flat),
            tuple(4 if quaternion else 1 for _, (_, quaternion) in flat),
            tuple(name for name, _ in flat),
        )

    @classmethod
    def of_channel(cls, topic: str, metadata: dict[str, str]) -> RawLayout:
        """The layout a raw channel's metadata records (the writer's own ``of``, replayed)."""
        try:
            fields = json.loads(metadata[FIELDS_KEY])
            columns = {str(p): np.zeros((1, 4) if int(w) == 4 else 1) for p, w in fields}
        except (KeyError, ValueError, TypeError):
            raise CdrError(
                f"{topic}'s channel lacks a readable field list (its metadata {FIELDS_KEY!r}), so its "
                "messages cannot be mapped to the source's names"
            ) from None
        return cls.of(topic.removeprefix(RAW_PREFIX + "/"), columns)

    @property
    def metadata(self) -> dict[str, str]:
        return {FIELDS_KEY: json.dumps([[p, w] for p, w in zip(self.paths, self.widths, strict=True)])}

    @property
    def schema_name(self) -> str:
        return TYPE_PREFIX + (_camel(self.source) or "Source")

    @property
    def ros2msg(self) -> str:
        """The ros2msg text: the top message, then one type per nested group (``lfbl/RawOdomTwist``),
        each field's source name as its comment."""
        tree: dict = {}
        for name, path, width in zip(self.names, self.paths, self.widths, strict=True):
            node, *parents, leaf = [tree, *name.split(".")]
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = {k: (path, name) for k in _QUATERNION} if width == 4 else (path, name)
        types: dict[str, str] = {}
        top = _ros2_type(tree, self.schema_name.removeprefix(f"{ROS2_PACKAGE}/msg/"), types)
        return top + "".join(f"{'=' * 80}\nMSG: {ROS2_PACKAGE}/{t}\n{text}" for t, text in types.items())

    @property
    def dtype(self) -> np.dtype:
        names = [_HEADER_FIELD, *(f"{n}.{k}" if w == 4 else n for n, w in self._columns() for k in _keys(w))]
        return np.dtype(
            {
                "names": names,
                "formats": ["<u4"] + ["<f8"] * (len(names) - 1),
                "offsets": [0, *(len(HEADER) + 8 * i for i in range(len(names) - 1))],
                "itemsize": len(HEADER) + 8 * (len(names) - 1),
            }
        )

    def _columns(self) -> list[tuple[str, int]]:
        return list(zip(self.names, self.widths, strict=True))

    def encode(self, columns: dict[str, np.ndarray]) -> list[bytes]:
        """One CDR payload per row of the source's columns (each (n,) or (n, 4))."""
        n = len(next(iter(columns.values())))
        record = np.zeros(n, self.dtype)
        record[_HEADER_FIELD] = HEADER_WORD
        for path, (name, width) in zip(self.paths, self._columns(), strict=True):
            values = np.asarray(columns[path], dtype=float)
            if width == 4:
                for i, k in enumerate(_QUATERNION):
                    record[f"{name}.{k}"] = values[:, i]
            else:
                record[name] = values
        return payloads_of(record)

    def decode(self, payloads: list[bytes]) -> dict[str, np.ndarray]:
        """The source's columns back from this layout's payloads.

        Raises:
            CdrError: a payload of another size or encapsulation.
        """
        records = records_of(self.dtype, payloads, f"{RAW_PREFIX}/{self.source}", self.schema_name)
        out = {}
        for path, (name, width) in zip(self.paths, self._columns(), strict=True):
            if width == 4:
                out[path] = np.stack([records[f"{name}.{k}"] for k in _QUATERNION], axis=1)
            else:
                out[path] = records[name].copy()
        return out


def _keys(width: int) -> tuple[str, ...]:
    return _QUATERNION if width == 4 else ("",)


def _free(node: dict, name: str, group: bool) -> str:
    """``name``, or ``name_2``, ``name_3``… where a field (or, for a field, anything) holds it: two
    source names can meet in one ROS 2 name (``Speed``, ``speed``)."""
    candidate, n = name, 1
    while candidate in node and not (group and isinstance(node[candidate], dict)):
        n += 1
        candidate = f"{name}_{n}"
    return candidate


def _leaves(tree: dict, prefix: str):
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _ros2_type(tree: dict, type_name: str, types: dict[str, str]) -> str:
    lines = []
    for key, value in tree.items():
        if isinstance(value, dict):
            nested = type_name + _camel(key)
            while nested in types:
                nested += "X"
            types[nested] = ""  # claimed before its own groups take names
            types[nested] = _ros2_type(value, nested, types)
            lines.append(f"{ROS2_PACKAGE}/{nested} {key}")
        else:
            path, name = value
            comment = f"  # {path}" if path != name else ""  # the source's own name, where it differs
            lines.append(f"float64 {key}{comment}")
    return "\n".join(lines) + "\n"
