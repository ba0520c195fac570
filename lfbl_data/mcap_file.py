"""An indexed MCAP file written one whole chunk at a time, the chunk's records laid out with numpy.

``mcap.Writer.add_message`` builds a record and an index entry in Python for every message, which
was most of the collector's time. A log is written an episode at a time anyway (one chunk each,
:mod:`lfbl_data.writer`), so this writer takes a chunk's messages as arrays (channel ids, log times,
payloads), packs every message header in one numpy call, joins headers and payloads in one
``bytes.join``, compresses the chunk with one zstd call and writes its message indexes as numpy
arrays. The CRC, the compression and the writes run on a writer thread (zlib and zstd release the
GIL), so the next episode is encoded while the last one is compressed; at most ``IN_FLIGHT`` chunks
wait there. Every other record (header, schemas, channels, metadata, chunk index, statistics, summary
offsets, footer) is mcap's own record class, written as ``mcap.Writer`` writes it; the data end
carries the data section's CRC (which ``mcap.Writer`` leaves 0), so a changed byte in a message index
or a record's framing is found too. The tests read the files back with mcap's seeking and
non-seeking readers with CRCs checked.
"""

from __future__ import annotations

import struct
import threading
import zlib
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = np.dtype(
    [
        ("opcode", "u1"),
        ("length", "<u8"),
        ("channel", "<u2"),
        ("sequence", "<u4"),
        ("log", "<u8"),
        ("pub", "<u8"),
    ]
)
"""A message record's fixed part (31 bytes, packed); the payload follows it."""
_MESSAGE_FIXED = _MESSAGE.itemsize - 9  # the record length counts everything after opcode and length
_INDEX_ENTRY = np.dtype([("log", "<u8"), ("offset", "<u8")])
IN_FLIGHT = 4
"""Chunks that may wait for the writer thread (what a killed writer loses beyond the chunk being
encoded; bounds the memory they hold)."""


class ChunkWriter:
    """Write an MCAP file: :meth:`register_schema`, :meth:`register_channel`, :meth:`add_metadata`,
    :meth:`add_chunk` any number of times, then :meth:`finish`. Schemas and channels registered before
    a chunk go into it (and into the summary), as ``mcap.Writer`` does. Each chunk is flushed to the
    stream once written; :meth:`flush` waits for the queued ones. An error on the writer thread (a full
    disk) is raised by the next call, and nothing is written after it."""

    def __init__(self, stream: BinaryIO, profile: str, library: str) -> None:
        self._stream = stream
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-writer")
        self._in_flight: deque[Future] = deque()
        self._failed = threading.Event()
        self._offset = 0
        self._data_crc = 0  # CRC-32 of the data section, every byte before DataEnd
        self._compressor = zstandard.ZstdCompressor(
            level=1
        )  # measured: faster than 3, and no larger on these logs
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._unwritten: list[Schema | Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._times: list[int] = []
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    # -- records --------------------------------------------------------------------------------
    def _submit(self, write: Callable[..., None], *args) -> None:
        """Queue ``write(*args)`` for the writer thread (writes run in the order queued)."""
        while self._in_flight and (self._in_flight[0].done() or len(self._in_flight) >= IN_FLIGHT):
            self._in_flight.popleft().result()  # raises what the writer thread raised
        self._in_flight.append(self._thread.submit(self._guarded, write, *args))

    def _guarded(self, write: Callable[..., None], *args) -> None:
        if self._failed.is_set():  # after a failed write the file's offsets are unknown: stop
            return
        try:
            write(*args)
        except BaseException:
            self._failed.set()
            raise

    def flush(self) -> None:
        """Wait until every queued write is in the stream, then flush it (not after a failed write)."""
        while self._in_flight:
            self._in_flight.popleft().result()
        if not self._failed.is_set():
            self._stream.flush()

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._offset += len(data)
        self._data_crc = zlib.crc32(data, self._data_crc)

    def _write_record(self, record) -> int:
        """Write one mcap record; return its offset."""
        builder = RecordBuilder()
        record.write(builder)
        start = self._offset
        self._write(builder.end())
        return start

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self.schemas) + 1, name=name, encoding=encoding, data=data)
        self.schemas[schema.id] = schema
        self._unwritten.append(schema)
        return schema.id

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        channel_id: int | None = None,
        metadata: dict[str, str] | None = None,
    ) -> int:
        """Declare a channel under ``channel_id`` (default: the next free id)."""
        channel_id = channel_id or max(self.channels, default=0) + 1
        assert channel_id not in self.channels, f"channel {channel_id} is declared twice"
        channel = Channel(
            id=channel_id,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self.channels[channel.id] = channel
        self._unwritten.append(channel)
        return channel.id

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        self._submit(self._write_metadata, name, values)

    def _write_metadata(self, name: str, values: dict[str, str]) -> None:
        builder = RecordBuilder()
        Metadata(name=name, metadata=values).write(builder)
        data = builder.end()
        self._metadata_indexes.append(MetadataIndex(offset=self._offset, length=len(data), name=name))
        self._write(data)

    def add_chunk(
        self,
        channel: np.ndarray,
        log_time: np.ndarray,
        payloads: Sequence[bytes],
        sequence: np.ndarray | None = None,
        publish_time: np.ndarray | None = None,
    ) -> None:
        """Write one chunk holding these messages (in the order given) and its message indexes
        (publish time: the log time unless given). The writer thread reads ``channel`` and
        ``log_time`` later: do not change them after the call."""
        n = len(payloads)
        if n == 0:
            return
        lengths = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
        head = np.zeros(n, dtype=_MESSAGE)
        head["opcode"] = Opcode.MESSAGE
        head["length"] = _MESSAGE_FIXED + lengths
        head["channel"] = channel
        head["sequence"] = 0 if sequence is None else sequence
        head["log"] = log_time
        head["pub"] = log_time if publish_time is None else publish_time
        prefix = self._definitions()
        sizes = _MESSAGE.itemsize + lengths
        starts = len(prefix) + np.concatenate(([0], np.cumsum(sizes)[:-1]))
        fixed = head.tobytes()
        width = _MESSAGE.itemsize
        records = [prefix]
        for i, payload in enumerate(payloads):  # two appends a message: the only per-message Python
            records.append(fixed[i * width : (i + 1) * width])
            records.append(payload)
        self._submit(self._write_chunk, b"".join(records), channel, log_time, starts)

    def _write_chunk(
        self, data: bytes, channel: np.ndarray, log_time: np.ndarray, starts: np.ndarray
    ) -> None:
        compressed = self._compressor.compress(data)
        start_time, end_time = int(log_time.min()), int(log_time.max())
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=start_time,
            message_end_time=end_time,
            uncompressed_crc=zlib.crc32(data),
            uncompressed_size=len(data),
        )
        chunk_start = self._write_record(chunk)
        chunk_length = self._offset - chunk_start
        index_start = self._offset
        offsets = self._write_indexes(channel, log_time, starts)
        self._times += [start_time, end_time]
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start_time,
                message_end_time=end_time,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._offset - index_start,
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )
        self._stream.flush()

    def _write_indexes(self, channel: np.ndarray, log_time: np.ndarray, starts: np.ndarray) -> dict[int, int]:
        """A chunk's message index records, one per channel (each entry: log time, offset of the
        message in the uncompressed chunk); returns where each was written."""
        offsets = {}
        for channel_id in np.unique(channel).tolist():
            mine = channel == channel_id
            entries = np.zeros(int(mine.sum()), dtype=_INDEX_ENTRY)
            entries["log"], entries["offset"] = log_time[mine], starts[mine]
            body = entries.tobytes()
            offsets[channel_id] = self._offset
            header = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(body), channel_id, len(body))
            self._write(header + body)
            self._counts[channel_id] = self._counts.get(channel_id, 0) + len(entries)
        return offsets

    def _definitions(self) -> bytes:
        """The schemas and channels not yet written, as records for the next chunk."""
        builder = RecordBuilder()
        for record in self._unwritten:
            record.write(builder)
        self._unwritten = []
        return builder.end()

    # -- the end --------------------------------------------------------------------------------
    def finish(self) -> None:
        """Write the data end, the summary (schemas, channels, statistics, chunk and metadata
        indexes, summary offsets), the footer and the closing magic, once every chunk is written."""
        try:
            self._submit(self._write_summary)
            self.flush()
        finally:
            self._thread.shutdown()

    def _write_summary(self) -> None:
        self._write_record(DataEnd(data_section_crc=self._data_crc))
        summary_start = self._offset
        builder = RecordBuilder()
        groups = [
            (Opcode.SCHEMA, list(self.schemas.values())),
            (Opcode.CHANNEL, list(self.channels.values())),
            (Opcode.STATISTICS, [self._statistics()]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ]
        offsets = []
        for opcode, records in groups:
            group_start = builder.count
            for record in records:
                record.write(builder)
            offsets.append(SummaryOffset(opcode, summary_start + group_start, builder.count - group_start))
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        footer_fields = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_fields, zlib.crc32(summary))
        self._write(summary)
        self._write_record(Footer(summary_start, summary_offset_start, crc))
        self._write(MAGIC)

    def _statistics(self) -> Statistics:
        return Statistics(
            attachment_count=0,
            channel_count=len(self.channels),
            channel_message_counts=dict(self._counts),
            chunk_count=len(self._chunk_indexes),
            message_count=sum(self._counts.values()),
            message_end_time=max(self._times, default=0),
            message_start_time=min(self._times, default=0),
            metadata_count=len(self._metadata_indexes),
            schema_count=len(self.schemas),
        )
