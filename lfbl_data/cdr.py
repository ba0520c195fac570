"""ROS 2 CDR for lfbl's per-step messages: one message of fixed-size fields is one numpy record.

Every field of a CDR message declared in :mod:`lfbl_data.schema` has a fixed size (float64, int64,
bool), so a message has one fixed layout: the 4-byte encapsulation header (plain CDR, little endian),
then each field at its natural alignment counted from the end of the header, groups inlined (CDR adds
nothing around a nested message). A batch of messages encodes as one structured array's bytes, and a
chunk's messages decode with one ``np.frombuffer``: no per-field Python on either side.
"""

from __future__ import annotations

import functools

import numpy as np
import polars as pl

from lfbl_data.declare import Field, Group, Message

HEADER = b"\x00\x01\x00\x00"
"""CDR_LE: representation 0x0001 (plain CDR, little endian), options 0."""
HEADER_WORD = int.from_bytes(HEADER, "little")
_NUMPY = {"number": "<f8", "integer": "<i8", "boolean": "u1"}


class CdrError(ValueError):
    """Payloads that are not the declared message in CDR (another writer's messages on lfbl's topic)."""


def fields(message: Message) -> list[tuple[str, str]]:
    """The message's fields in CDR order as (frame column, kind): a group's as ``x.V``."""
    out = []
    for member in message.members:
        if isinstance(member, Group):
            assert all(isinstance(f, Field) for f in member.members), "CDR groups hold fields only"
            out += [(f"{member.name}.{f.name}", f.kind) for f in member.members]
        else:
            assert isinstance(member, Field), f"{member.name}: a CDR message holds fields and groups"
            out.append((member.name, member.kind))
    return out


@functools.cache
def layout(message: Message) -> np.dtype:
    """The message as a numpy record: ``header``, then each field at its CDR offset."""
    names, formats, offsets, at = ["header"], ["<u4"], [0], 0
    for name, kind in fields(message):
        size = np.dtype(_NUMPY[kind]).itemsize
        at = -(-at // size) * size  # CDR aligns a primitive to its own size, from the header's end
        names.append(name)
        formats.append(_NUMPY[kind])
        offsets.append(len(HEADER) + at)
        at += size
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": len(HEADER) + at})


def encode(message: Message, values: dict[str, np.ndarray]) -> list[bytes]:
    """One CDR payload per row: ``values`` holds each field's (n,) array and each group's (n, fields)."""
    n = len(values[message.members[0].name])
    record = np.zeros(n, layout(message))
    record["header"] = HEADER_WORD
    for member in message.members:
        if isinstance(member, Group):
            for i, f in enumerate(member.members):
                record[f"{member.name}.{f.name}"] = values[member.name][:, i]
        else:
            record[member.name] = values[member.name]
    return payloads_of(record)


def payloads_of(record: np.ndarray) -> list[bytes]:
    """One payload per row of a structured array (its first field the CDR header)."""
    data, size = record.tobytes(), record.itemsize
    return [data[i : i + size] for i in range(0, len(data), size)]


def decode(message: Message, payloads: list[bytes]) -> np.ndarray:
    """The records of ``payloads`` (every one this message in CDR).

    Raises:
        CdrError: a payload of another size or encapsulation.
    """
    return records_of(layout(message), payloads, message.topic, message.ros2_name)


def records_of(dtype: np.dtype, payloads: list[bytes], topic: str, type_name: str) -> np.ndarray:
    """``payloads`` as records of ``dtype`` (its first field the CDR header), checked.

    Raises:
        CdrError: a payload of another size or encapsulation.
    """
    data = b"".join(payloads)
    if len(data) != dtype.itemsize * len(payloads):
        sizes = sorted({len(p) for p in payloads} - {dtype.itemsize})
        raise CdrError(f"{topic} messages of {sizes[0]} bytes where {type_name} has {dtype.itemsize}")
    records = np.frombuffer(data, dtype)
    if (records[dtype.names[0]] != HEADER_WORD).any():
        raise CdrError(f"{topic} messages that are not little-endian plain CDR")
    return records


def frame(message: Message, parts: list[np.ndarray]) -> pl.DataFrame:
    """Decoded records (one array a chunk) as a frame, a column per field (bool fields as booleans).
    Each column is gathered from the parts on its own, so the records and the frame are never both
    whole in memory twice over."""
    columns = {}
    for name, kind in fields(message):
        column = np.concatenate([part[name] for part in parts])
        columns[name] = column.astype(bool) if kind == "boolean" else column
    return pl.DataFrame(columns)
