"""Walk an MCAP file record by record, checking every CRC and stepping over what is damaged.

mcap's own readers stop at the first bad record (``StreamReader``) or need an intact summary
(``SeekingReader``). A log reader must instead keep every chunk that passes its CRC, drop the ones that
do not, and go on after them, so a flipped byte costs one episode (one chunk) and a cut file keeps
everything before the cut. The record framing is walked in :mod:`lfbl_data.framing` (each body
parsed by mcap's record classes). Where a record's framing is damaged (a changed opcode or length),
the walk resumes at the next record an intact summary's chunk index names, as an indexed reader
would reach it, or else at the next chunk that passes its CRC.

Where the bytes are checked:
- chunks: their ``uncompressed_crc`` (zlib CRC-32 of the records inside);
- each chunk's message indexes (no CRC of their own), against the messages the chunk holds: a reader
  that trusts them (Foxglove, mcap's ``SeekingReader``) would lose or refuse the messages they miss;
- the data section (every byte before ``DataEnd``, message indexes included): the ``DataEnd``
  record's ``data_section_crc``, where the writer set one (format 3);
- the summary (schemas and channels repeated at the end): the footer's ``summary_crc``; a summary that
  fails it is ignored;
- metadata records, which MCAP does not checksum: lfbl's writer adds a ``crc32`` key over the record's
  name and other keys (:func:`metadata_crc`); a record that fails it is dropped.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from io import BytesIO

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    McapRecord,
    Metadata,
)

from lfbl_data.framing import (
    FRAME,
    PARSE_ERRORS,
    PARSERS,
    ChunkPayloads,
    IndexCheck,
    RawMessage,
    checked_chunk_data,
    chunk_records,
    parse,
    record_frame,
)

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_BODY = 20  # summary_start, summary_offset_start (8 bytes each), summary_crc (4)

_SKIPPED = {
    Opcode.CHUNK_INDEX,
    Opcode.METADATA_INDEX,
    Opcode.STATISTICS,
    Opcode.SUMMARY_OFFSET,
    Opcode.ATTACHMENT,
    Opcode.ATTACHMENT_INDEX,
}
"""Records that only serve seeking readers: stepped over by their length, never parsed (the summary's
are covered by its CRC). Message indexes are checked, with numpy, by :class:`IndexCheck`."""


class NotMcapError(ValueError):
    """The bytes do not start with the MCAP magic."""


@dataclass
class ScanReport:
    """What a walk over a file kept and skipped."""

    file_size: int
    bytes_read: int = 0
    """Bytes up to the end of the last record that could be read."""
    complete: bool = False
    """The file ends with its footer and closing magic."""
    records: int = 0
    damage: list[str] = field(default_factory=list)
    """One line per damaged stretch that was skipped (byte offset and what was there)."""
    bad_indexes: list[int] = field(default_factory=list)
    """Byte offsets of the chunks whose message indexes do not match their messages."""
    unindexed: int = 0
    """Messages those indexes miss or misplace: what a reader that trusts them would lose or refuse."""
    dropped: int = 0
    """Stretches that may have held messages: chunks that fail their checks, damage skipped without
    the summary's index to say that no chunk lay in it."""


def metadata_crc(name: str, values: dict[str, str]) -> str:
    """The ``crc32`` key lfbl writes into each metadata record: CRC-32 over its name and other keys."""
    text = "\0".join([name, *(f"{k}\0{v}" for k, v in sorted(values.items()) if k != "crc32")])
    return f"{zlib.crc32(text.encode()):08x}"


def metadata_intact(record: Metadata) -> bool:
    """False for a metadata record whose ``crc32`` key does not match it (records without the key,
    from other writers or older lfbl logs, cannot be checked and are taken as they are)."""
    expected = record.metadata.get("crc32")
    return expected is None or expected == metadata_crc(record.name, record.metadata)


def _resync(data: bytes, start: int) -> int | None:
    """The offset of the next chunk whose CRC checks, searching from ``start`` (after damage to a
    record's framing, the next record boundary is unknown)."""
    pos = start
    while (pos := data.find(bytes([Opcode.CHUNK]), pos)) != -1:
        frame = record_frame(data, pos)
        if frame is not None:
            try:
                chunk = parse(data, pos, Opcode.CHUNK, frame[1])
                if isinstance(chunk, Chunk) and chunk.uncompressed_crc != 0:
                    checked_chunk_data(chunk)
                    return pos
            except PARSE_ERRORS:
                pass
        pos += 1
    return None


def _summary_intact(data: bytes, footer: Footer, footer_pos: int) -> bool:
    if footer.summary_crc == 0 or footer.summary_start == 0:
        return footer.summary_crc == 0
    # The CRC runs from the summary's first byte through the footer's fields before summary_crc.
    covered = data[footer.summary_start : footer_pos + FRAME + _FOOTER_BODY - 4]
    return zlib.crc32(covered) == footer.summary_crc


def checked_records(
    data: bytes,
    report: ScanReport,
    grouped: bool = False,
    live_size: Callable[[], int] | None = None,
) -> Iterator[tuple[bool, McapRecord | RawMessage | ChunkPayloads]]:
    """Every record of an MCAP file that passes its checks, chunks unpacked (messages as
    :class:`RawMessage`, or ``grouped`` one :class:`ChunkPayloads` a chunk), in file order, as
    ``(in_summary, record)``; what is skipped is described in ``report``. ``live_size``: the file's
    size now; where it falls under the map's, the scan stops before touching what is gone (a mapped
    page past a file's end kills the process). Raises NotMcapError: no MCAP magic."""
    if data[: len(MAGIC)] != MAGIC:
        raise NotMcapError("does not start with the MCAP magic bytes")
    pos, in_summary, summary = len(MAGIC), False, []
    report.bytes_read = pos
    vouched = _opening(data, report, live_size)  # then the indexes are as written: no check of their own
    landmarks = _landmarks(data)
    indexes: tuple[int, IndexCheck] | None = None  # the last chunk's, until its index records end
    released = 0
    while pos < len(data):
        released = _release(data, released, pos)
        if _shrank(data, live_size, pos, report):
            return
        frame = _framed(data, pos, landmarks, report)
        if frame is not None and frame[0] == Opcode.MESSAGE_INDEX and indexes is not None:
            indexes[1].add(data[pos + FRAME : frame[1]])
            pos = report.bytes_read = frame[1]
            continue
        indexes = _close_indexes(indexes, report)
        if frame is not None and frame[0] in _SKIPPED | {Opcode.MESSAGE_INDEX}:
            _out_of_place(frame[0], pos, in_summary, report)
            pos = report.bytes_read = frame[1]  # a dropped chunk's indexes, or a summary record
            continue
        if frame is None or frame[0] not in PARSERS:
            if (resumed := _skip_damage(data, pos, frame, report, landmarks)) is None:
                return  # a cut (or damaged) tail: everything before it has been yielded
            pos = resumed
            continue
        opcode, end = frame
        try:
            record = parse(data, pos, opcode, end)
            chunked = isinstance(record, Chunk)
            inner, check = chunk_records(record, grouped, not vouched) if chunked else ([record], None)
        except PARSE_ERRORS as err:
            what = "a chunk that fails its CRC check" if opcode == Opcode.CHUNK else f"record {opcode:#04x}"
            report.damage.append(f"byte {pos}: {what} ({type(err).__name__}), dropped")
            report.dropped += opcode == Opcode.CHUNK
            pos = end
            continue
        if check is not None:
            indexes = (pos, check)
        if isinstance(record, DataEnd):
            in_summary = True
            _check_data_crc(data, record, pos, vouched, report)
        if isinstance(record, Footer):
            yield from _summary(data, record, pos, end, summary if in_summary else None, report)
            return
        yield from _kept(inner, pos, summary if in_summary else None, report)
        pos = report.bytes_read = end
    _close_indexes(indexes, report)


def _framed(data: bytes, pos: int, landmarks: np.ndarray, report: ScanReport) -> tuple[int, int] | None:
    """The (opcode, end) of the record at ``pos``, or None where its framing is damaged: it runs past
    the file's end, over a chunk the summary's index names (a broken length), or it is a footer
    before the file's end (a changed opcode)."""
    frame = record_frame(data, pos)
    if frame is not None and (passed := _passes_a_landmark(landmarks, pos, frame)) is not None:
        report.damage.append(
            f"bytes {pos}–{passed}: a record whose length runs over an indexed chunk, skipped"
        )
        return None
    if frame is not None and frame[0] == Opcode.FOOTER and frame[1] + len(MAGIC) < len(data):
        report.damage.append(f"byte {pos}: a footer record in the middle of the file (a changed byte)")
        return None
    return frame


def _landmarks(data: bytes | mmap.mmap) -> np.ndarray:
    """Where records are known to start, from an intact summary: every chunk (its chunk index) and
    the data end. Damage to a record's framing in the data section is skipped to the next one, so a
    changed opcode or length cannot hide the chunks after it (Foxglove's reader reaches them through
    the same index). Empty without a footer and a summary that passes its CRC."""
    footer_at = len(data) - len(MAGIC) - FRAME - _FOOTER_BODY
    if footer_at <= len(MAGIC) or data[footer_at] != Opcode.FOOTER or data[-len(MAGIC) :] != MAGIC:
        return np.zeros(0, np.int64)
    try:
        footer = parse(data, footer_at, Opcode.FOOTER, footer_at + FRAME + _FOOTER_BODY)
    except PARSE_ERRORS:
        return np.zeros(0, np.int64)
    if not footer.summary_start or footer.summary_crc == 0 or not _summary_intact(data, footer, footer_at):
        return np.zeros(0, np.int64)
    starts, pos = [footer.summary_start - FRAME - 4], footer.summary_start  # the data end: frame, CRC
    while pos < footer_at and (frame := record_frame(data, pos)) is not None:
        if frame[0] == Opcode.CHUNK_INDEX:
            try:
                starts.append(_chunk_index(data, pos, frame[1]).chunk_start_offset)
            except PARSE_ERRORS:
                pass
        pos = frame[1]
    return np.unique(np.array([s for s in starts if len(MAGIC) < s < footer_at], np.int64))


def _chunk_index(data: bytes | mmap.mmap, pos: int, end: int) -> ChunkIndex:
    return ChunkIndex.read(ReadDataStream(BytesIO(data[pos + FRAME : end])))


def _passes_a_landmark(landmarks: np.ndarray, pos: int, frame: tuple[int, int]) -> int | None:
    """The first known record start strictly inside the record framed at ``pos`` (its length is
    damaged), or None."""
    at = int(np.searchsorted(landmarks, pos, side="right"))
    return int(landmarks[at]) if at < len(landmarks) and landmarks[at] < frame[1] else None


def _kept(
    records: list, pos: int, summary: list | None, report: ScanReport
) -> Iterator[tuple[bool, McapRecord | RawMessage | ChunkPayloads]]:
    """A record's contents that pass their checks (a metadata record its CRC key); in the summary
    (``summary`` not None) held back until the footer's CRC vouches for them."""
    for one in records:
        if isinstance(one, Metadata) and not metadata_intact(one):
            report.damage.append(f"byte {pos}: metadata record {one.name!r} fails its CRC, dropped")
            continue
        report.records += 1
        if summary is not None:
            summary.append(one)
        else:
            yield False, one


def _shrank(data: bytes, live_size: Callable[[], int] | None, pos: int, report: ScanReport) -> bool:
    """Whether the file is now shorter than it was mapped (another program cut it while it was read);
    then the scan ends at ``pos``, keeping what it has read."""
    if live_size is None or (size := live_size()) >= len(data):
        return False
    report.damage.append(
        f"the file shrank from {len(data):,} to {size:,} bytes while it was read (another program cut "
        f"it): the records from byte {pos:,} on were not read"
    )
    return True


def _opening(data: bytes | mmap.mmap, report: ScanReport, live_size: Callable[[], int] | None) -> bool:
    """Check that the file begins with its header record; whether its data CRC vouches for it."""
    if data[len(MAGIC) : len(MAGIC) + 1] != bytes([Opcode.HEADER]):
        report.damage.append("the header record is damaged (the file does not begin with one)")
    return _data_crc_holds(data, live_size)


def _data_crc_holds(data: bytes, live_size: Callable[[], int] | None) -> bool:
    """Whether the file ends in a footer after a data end whose CRC vouches for every byte before it
    (the data section as its writer wrote it, message indexes included)."""
    footer_at = len(data) - len(MAGIC) - FRAME - _FOOTER_BODY
    if footer_at <= len(MAGIC) or data[footer_at] != Opcode.FOOTER or data[-len(MAGIC) :] != MAGIC:
        return False
    (summary_start,) = struct.unpack_from("<Q", data, footer_at + FRAME)
    end_at = (summary_start or footer_at) - FRAME - 4  # the data end record: frame and a CRC
    if not len(MAGIC) <= end_at < footer_at or data[end_at] != Opcode.DATA_END:
        return False
    (crc,) = struct.unpack_from("<I", data, end_at + FRAME)
    if crc == 0:
        return False
    found = 0
    for lo in range(0, end_at, _RELEASE):
        if live_size is not None and live_size() < len(data):
            return False  # cut while read: the main walk says so, and where
        with memoryview(data) as view:
            found = zlib.crc32(view[lo : min(end_at, lo + _RELEASE)], found)
        _release(data, lo, min(end_at, lo + _RELEASE), at_least=0)
    return found == crc


_RELEASE = 1 << 26
"""Bytes of a mapped file read before the scan lets the kernel drop them from memory (64 MiB)."""


def _release(data: bytes | mmap.mmap, start: int, end: int, at_least: int = _RELEASE) -> int:
    """Let the kernel drop a mapped file's pages in [start, end) from this process's memory (read
    again from the file if needed), so a scan holds about the stretch it is at, not the whole file;
    returns where the pages are released up to (``start`` is one, page-aligned)."""
    if not isinstance(data, mmap.mmap) or end - start < at_least:
        return start
    stop = end - end % mmap.PAGESIZE
    if stop > start:
        data.madvise(mmap.MADV_DONTNEED, start, stop - start)
    return stop


def _check_data_crc(
    data: bytes | mmap.mmap, end: DataEnd, pos: int, vouched: bool, report: ScanReport
) -> None:
    if vouched or end.data_section_crc == 0:
        return
    with memoryview(data) as view:
        if zlib.crc32(view[:pos]) != end.data_section_crc:
            report.damage.append("the data section fails its CRC check: a byte outside the chunks changed")


def _out_of_place(opcode: int, pos: int, in_summary: bool, report: ScanReport) -> None:
    """A record lfbl steps over: in the data section only a message index belongs there (a summary
    kind or an attachment there is another record whose opcode changed)."""
    if not in_summary and opcode != Opcode.MESSAGE_INDEX:
        report.damage.append(
            f"byte {pos}: a record of kind {opcode:#04x} in the data section (damaged), skipped"
        )


def _skip_damage(
    data: bytes, pos: int, frame: tuple[int, int] | None, report: ScanReport, landmarks: np.ndarray
) -> int | None:
    """Where to go on after an unreadable record at ``pos``: the next record the summary's index
    knows of, else the next chunk that checks, or None."""
    at = int(np.searchsorted(landmarks, pos, side="right"))
    resumed = int(landmarks[at]) if at < len(landmarks) else _resync(data, pos + 1)
    report.dropped += at >= len(landmarks) or pos in landmarks  # a chunk may be in what is skipped
    if resumed is None:
        if frame is not None:
            report.damage.append(f"byte {pos}: a record of unknown kind {frame[0]:#04x}")
        return None
    how = "the next chunk the summary's index names" if at < len(landmarks) else "the next chunk"
    report.damage.append(f"bytes {pos}–{resumed}: unreadable records, skipped to {how}")
    return resumed


def _summary(
    data: bytes, footer: Footer, pos: int, end: int, summary: list | None, report: ScanReport
) -> Iterator[tuple[bool, McapRecord]]:
    """The summary's records held back, if the footer's CRC vouches for them; the file's end.
    ``summary`` None: no data end came before the footer (it was damaged)."""
    if summary is None:
        report.damage.append("no data end record before the footer: it was damaged")
        summary = []
    intact = _summary_intact(data, footer, pos)
    if not intact:
        report.damage.append("the summary section fails its CRC check; it was not used")
    for kept in summary if intact else []:
        yield True, kept
    report.complete = data[end:] == MAGIC
    report.bytes_read = end + len(MAGIC) if report.complete else end


def _close_indexes(indexes: tuple[int, IndexCheck] | None, report: ScanReport) -> None:
    """Count what a chunk's message indexes (now all read) miss."""
    if indexes is not None and (missed := indexes[1].missed()):
        report.bad_indexes.append(indexes[0])
        report.unindexed += missed
