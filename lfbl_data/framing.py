"""An MCAP file's record framing and its chunks: how lfbl's scan reads the records it checks.

The framing (opcode, length, body) is walked here; each body is parsed by mcap's record classes, and
a chunk's records are unpacked with one ``struct`` call a message (several times faster than mcap's
``Message``). A chunk's message indexes are checked against its messages by :class:`IndexCheck`.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from collections.abc import Callable
from io import BytesIO
from typing import NamedTuple

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

MESSAGE_HEAD = struct.Struct("<BQH")
"""A record's opcode and length, and (for a message) its channel id; the payload starts 31 bytes in."""
FRAME = 9  # opcode (1 byte) + record length (8 bytes)
PARSERS: dict[int, Callable[[ReadDataStream, int], McapRecord]] = {
    Opcode.HEADER: lambda s, n: Header.read(s),
    Opcode.FOOTER: lambda s, n: Footer.read(s),
    Opcode.SCHEMA: lambda s, n: Schema.read(s),
    Opcode.CHANNEL: lambda s, n: Channel.read(s),
    Opcode.MESSAGE: lambda s, n: Message.read(s, n),
    Opcode.CHUNK: lambda s, n: Chunk.read(s),
    Opcode.METADATA: lambda s, n: Metadata.read(s),
    Opcode.DATA_END: lambda s, n: DataEnd.read(s),
}
"""The record kinds a reader of lfbl logs needs, parsed by mcap's classes."""
INDEX_ENTRY = np.dtype([("log", "<u8"), ("offset", "<u8")])

# A damaged body can raise almost anything from mcap's parsers; each is the same fact: unreadable.
PARSE_ERRORS = (
    McapError,
    struct.error,
    zstandard.ZstdError,
    UnicodeDecodeError,
    ValueError,
    EOFError,
    KeyError,
    IndexError,
    MemoryError,
    OverflowError,
)


def record_frame(data: bytes, pos: int) -> tuple[int, int] | None:
    """(opcode, end offset) of the record starting at ``pos``, or None when it runs past the end."""
    if pos + FRAME > len(data):
        return None
    opcode = data[pos]
    (length,) = struct.unpack_from("<Q", data, pos + 1)
    end = pos + FRAME + length
    return (opcode, end) if end <= len(data) else None


def parse(data: bytes, pos: int, opcode: int, end: int) -> McapRecord:
    body = ReadDataStream(BytesIO(data[pos + FRAME : end]))
    return PARSERS[opcode](body, end - pos - FRAME)


class RawMessage(NamedTuple):
    """A message record as it sits in a chunk (the payload is not decoded)."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


class ChunkPayloads(NamedTuple):
    """A chunk's message payloads by channel id, in file order (what a reader that decodes whole
    topics at once needs; :class:`RawMessage` keeps each message's times too)."""

    by_channel: dict[int, list[bytes]]


def chunk_records(
    chunk: Chunk, grouped: bool = False, check_indexes: bool = True
) -> tuple[list[McapRecord | RawMessage | ChunkPayloads], IndexCheck | None]:
    """The records of a chunk whose CRC checks: schemas and channels parsed by mcap; messages as
    :class:`RawMessage` (one ``unpack_from`` each, several times faster than mcap's ``Message``) or,
    ``grouped``, as one :class:`ChunkPayloads` (faster still: no object per message); and the check
    its message indexes must pass."""
    data = checked_chunk_data(chunk)
    if data is None:  # lz4 and the like: not written by lfbl; mcap's own path handles them
        return breakup_chunk(chunk, validate_crc=chunk.uncompressed_crc != 0), None
    records: list[McapRecord | RawMessage | ChunkPayloads] = []
    by_channel: defaultdict[int, list[bytes]] = defaultdict(list)
    starts: list[int] = []  # each message's offset, for the index check
    channels: list[int] = []
    pos, end_of_data, unpack = 0, len(data), struct.unpack_from
    head = MESSAGE_HEAD.unpack_from
    message = Opcode.MESSAGE
    while pos < end_of_data:
        if end_of_data - pos >= MESSAGE_HEAD.size:  # the hot loop: one unpack a message
            opcode, length, channel = head(data, pos)
        else:
            opcode, length = unpack("<BQ", data, pos)
        end = pos + FRAME + length
        if end > end_of_data:
            raise ValueError("a record runs past the end of its chunk")
        if opcode == message:
            if check_indexes:
                starts.append(pos)
                channels.append(channel)
            if grouped:
                by_channel[channel].append(data[pos + 31 : end])
            else:
                records.append(RawMessage(*unpack("<HIQQ", data, pos + FRAME), data[pos + 31 : end]))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            records.append(parse(data, pos, opcode, end))
        pos = end
    if by_channel:
        records.append(ChunkPayloads(dict(by_channel)))
    if not check_indexes:
        return records, None
    return records, IndexCheck(data, np.array(starts, dtype=np.uint64), np.array(channels))


class IndexCheck:
    """A chunk's message index records against its messages. An index is right when it lists its
    channel's messages, each once, by the offset of its record and its log time; every channel with
    messages needs one. Checked with numpy when the chunk's index records have all been read: one
    comparison of them all in the order lfbl writes them (by channel, then offset), channel by channel
    only where that fails."""

    def __init__(self, data: bytes, starts: np.ndarray, channels: np.ndarray) -> None:
        self._data, self._starts, self._channels = data, starts, channels
        self._records: list[tuple[int, bytes]] = []
        self._malformed = False

    def add(self, body: bytes) -> None:
        """One message index record's body (after opcode and length)."""
        if len(body) < 6:
            self._malformed = True
            return
        channel, length = struct.unpack_from("<HI", body)
        if 6 + length != len(body) or length % INDEX_ENTRY.itemsize:
            self._malformed = True
            return
        self._records.append((channel, body[6:]))

    def _logged(self) -> np.ndarray:
        """Every message's log time, read from its record (bytes 15–22)."""
        at = self._starts.astype(np.int64)[:, None] + np.arange(15, 23)
        return np.frombuffer(self._data, np.uint8)[at].copy().view("<u8")[:, 0]

    def missed(self) -> int:
        """Messages of this chunk that its indexes miss or misplace (0: they are right)."""
        if not len(self._starts):
            return int(bool(self._records) or self._malformed)
        entries = np.frombuffer(b"".join(body for _, body in self._records), INDEX_ENTRY)
        sizes = [len(body) // INDEX_ENTRY.itemsize for _, body in self._records]
        labels = np.repeat(np.array([c for c, _ in self._records], dtype=self._channels.dtype), sizes)
        order = np.argsort(self._channels, kind="stable")
        logged = self._logged()
        if (
            not self._malformed
            and np.array_equal(labels, self._channels[order])
            and np.array_equal(entries["offset"], self._starts[order])
            and np.array_equal(entries["log"], logged[order])
        ):
            return 0
        return self._missed_by_channel(entries, labels, logged)

    def _missed_by_channel(self, entries: np.ndarray, labels: np.ndarray, logged: np.ndarray) -> int:
        """The slow path: each channel's messages against its own index record (in any order)."""
        found = [c for c, _ in self._records]
        missed = int(
            self._malformed or len(found) != len(set(found)) or not set(found) <= set(self._channels)
        )
        for channel in np.unique(self._channels).tolist():
            mine = self._channels == channel
            got = np.sort(entries[labels == channel], order="offset")
            if not (
                found.count(channel) == 1
                and np.array_equal(got["offset"], self._starts[mine])
                and np.array_equal(got["log"], logged[mine])
            ):
                missed += int(mine.sum())
        return missed


def checked_chunk_data(chunk: Chunk) -> bytes | None:
    """The chunk's records, decompressed and checked against its CRC (None: a compression that
    lfbl does not write)."""
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "":
        data = chunk.data
    else:
        return None
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"chunk holds {len(data)} bytes, not the {chunk.uncompressed_size} it declares")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    return data
