"""A log file's records, checked and decoded: the CRC-checked walk over every record, the step
payloads decoded into polars frames, and the report of what a damaged or cut file lost.

The whole file is read in one pass with mcap's :class:`~mcap.stream_reader.StreamReader` (the reader
under ``NonSeekingReader``, which never needs the summary at the end of a file and never sorts by log
time, so a file without its footer still yields every complete chunk). CDR steps decode with one
``np.frombuffer`` per chunk; format 1–2's JSON steps are joined into NDJSON and parsed by polars."""

from __future__ import annotations

import mmap
import os
from collections import defaultdict
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
from mcap.records import Channel, McapRecord, Message, Metadata, Schema

from lfbl_data import cdr, schema
from lfbl_data.errors import LfblError, first_line
from lfbl_data.framing import ChunkPayloads, RawMessage
from lfbl_data.scan import NotMcapError, ScanReport, checked_records, metadata_crc


class LogFormatError(LfblError, ValueError):
    """A file that is not an lfbl log of a format this version reads."""


class LogSalvageWarning(UserWarning):
    """A log was cut short (a killed collector) or damaged; what passed its checks was kept."""


@dataclass
class SalvageReport(ScanReport):
    """What reading a file recovered, and what it lost."""

    partial_episodes: list[int] = field(default_factory=list)
    """Episodes with steps in the file but not all of them, or no end message."""
    lost_episodes: list[int] = field(default_factory=list)
    """Episodes the file was written with that are not in it at all (a damaged chunk, a cut)."""

    def describe(self, path: Path | str, recovered_from: str | None = None) -> str:
        parts = []
        if not self.complete:
            # never negative: a file still being written can grow past the size it had when the read began
            size = max(self.file_size, self.bytes_read)
            parts.append(
                f"{path} was cut short (no MCAP footer): the last {size - self.bytes_read} of {size} bytes "
                "were not read (cut mid-record, or still being written)"
            )
        if self.damage:
            parts.append(
                f"{path} is damaged in {len(self.damage)} place(s) (what fails a check is left out): "
                + "; ".join(self.damage[:3])
                + ("; ..." if len(self.damage) > 3 else "")
            )
        if self.bad_indexes:
            parts.append(
                f"the message indexes of {len(self.bad_indexes)} chunk(s) (at byte {self.bad_indexes[0]}"
                f"{', ...' if len(self.bad_indexes) > 1 else ''}) do not match their messages: a reader that "
                f"trusts them (Foxglove, mcap's SeekingReader) would lose or refuse {self.unindexed} "
                "message(s); lfbl read every message from the chunks themselves"
            )
        if self.lost_episodes:
            parts.append(f"episode(s) {_ranges(self.lost_episodes)} are lost")
        if self.partial_episodes:
            parts.append(f"episode(s) {_ranges(self.partial_episodes)} are partial")
        if recovered_from is not None and self.complete and not self.damage:
            return f"{path} was recovered from {recovered_from}, where " + "; ".join(parts)
        return "; ".join(parts) + (
            ". Every value kept passed its CRC check; run 'lfbl-collect recover IN OUT' to rewrite it as a "
            "complete file with its indexes rebuilt."
        )


def _ranges(numbers: list[int]) -> str:
    """[1, 2, 3, 7] → '1-3, 7' (a damaged file can lose thousands of episodes)."""
    spans: list[list[int]] = []
    for n in numbers:
        if spans and n == spans[-1][1] + 1:
            spans[-1][1] = n
        else:
            spans.append([n, n])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in spans)


def _check_channel(path: Path, channel: Channel, schemas: dict[int, Schema]) -> None:
    """Refuse a channel that is not an lfbl topic under its schema (format 3's, or the JSON one of
    formats 1–2) before any of its messages is decoded."""
    found = schemas.get(channel.schema_id)
    found_name = found.name if found else "<none>"
    if schema.is_raw_topic(channel.topic) and schema.is_raw_title(found_name):
        return  # an imported source's raw values: kept in the file, not read here
    spec = schema.TOPICS.get(channel.topic)
    if spec is None:
        known = ", ".join(schema.TOPICS)
        raise LogFormatError(
            f"{path}: topic '{channel.topic}' with schema '{found_name}' ({channel.message_encoding}) "
            f"is not part of the lfbl log format {schema.FORMAT_VERSION} (known topics: {known}); "
            "write logs with lfbl-collect, or drop that topic"
        )
    accepted = {(spec.name, spec.message_encoding)}
    if channel.topic in schema.LEGACY_TITLES:
        accepted.add((schema.LEGACY_TITLES[channel.topic], "json"))
    if (found_name, channel.message_encoding) not in accepted:
        raise LogFormatError(
            f"{path}: topic '{channel.topic}' has schema '{found_name}' ({channel.message_encoding}) where "
            f"the lfbl log format {schema.FORMAT_VERSION} has '{spec.name}' ({spec.message_encoding}): the "
            "file was written by another program under lfbl's topic names, or by a newer lfbl; read it with "
            "the program that wrote it"
        )


def checked_file_records(
    path: Path, report: ScanReport, grouped: bool = False
) -> Iterator[tuple[bool, McapRecord | RawMessage | ChunkPayloads]]:
    """:func:`~lfbl_data.scan.checked_records` of a file, refusing one that is not MCAP. The file is
    mapped into memory, not read (the scan releases what it has passed: memory stays bounded), and
    the scan stops where another program cuts the file while it is read (instead of touching a page
    that is gone, which would kill the process)."""
    try:
        file = open(path, "rb")
    except IsADirectoryError:
        raise LogFormatError(f"{path} is a folder, not an MCAP file") from None
    with file:
        size = os.fstat(file.fileno()).st_size
        data = mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        try:
            live_size = (lambda: os.fstat(file.fileno()).st_size) if size else None
            yield from checked_records(data, report, grouped, live_size)
        except NotMcapError as err:
            kind = "is empty" if not size else f"is not an MCAP file: it {err}"
            raise LogFormatError(f"{path} {kind}; give a log written by lfbl-collect") from None
        finally:
            if size:
                data.close()


def without_crc_less(metadata: dict[str, dict[str, str]], report: ScanReport) -> dict[str, dict[str, str]]:
    """The metadata records but those without a ``crc32`` key where the format gives every record one
    (since format 2; the scan has checked the key): such a record is damaged, its key garbled, or not a
    record at all (a chunk whose opcode was flipped to metadata's)."""
    if metadata.get("lfbl.format", {}).get("version") in (None, "1"):
        return metadata
    dropped = [name for name, values in metadata.items() if "crc32" not in values]
    report.damage += [f"metadata record {name!r} has no CRC key (damaged), dropped" for name in dropped]
    return {name: values for name, values in metadata.items() if name not in dropped}


def _checked_metadata(metadata: dict[str, dict[str, str]], report: ScanReport) -> dict[str, dict[str, str]]:
    """The metadata that passes its checks, without their ``crc32`` keys."""
    kept = without_crc_less(metadata, report)
    return {name: {k: v for k, v in values.items() if k != "crc32"} for name, values in kept.items()}


class _JsonSteps:
    """Parses format 1–2 ``/lfbl/step`` JSON payloads in batches on a worker thread while the scan goes
    on: polars parses JSON without holding the GIL, so parsing overlaps the Python record walk."""

    batch = 20_000

    def __init__(self) -> None:
        self._pool: ThreadPoolExecutor | None = None
        self._pending: list[bytes] = []
        self._parts: list[Future] = []

    def add(self, payloads: list[bytes]) -> None:
        self._pending += payloads
        if len(self._pending) >= self.batch:
            self._submit()

    def _submit(self) -> None:
        if self._pending:
            self._pool = self._pool or ThreadPoolExecutor(max_workers=1)
            self._parts.append(self._pool.submit(_frame, self._pending, schema.legacy_step_polars_schema()))
            self._pending = []

    def frame(self) -> pl.DataFrame:
        """Every step parsed, in file order, its groups unnested (``x.V``)."""
        self._submit()
        try:
            parts = [part.result() for part in self._parts]
        finally:
            if self._pool is not None:
                self._pool.shutdown()
        frame = pl.concat(parts) if parts else pl.DataFrame(schema=schema.legacy_step_polars_schema())
        return frame.unnest([*schema.STEP_GROUPS, *schema.MEASURED_GROUPS], separator=".")


class _Payloads:
    """A scan's messages by topic, decoded as they come where that keeps memory small: a CDR topic's
    messages chunk by chunk into numpy records, format 1–2 JSON steps on :class:`_JsonSteps`' thread;
    the other JSON topics (a few messages an episode) are kept as bytes and parsed at the end."""

    def __init__(self) -> None:
        self.records: defaultdict[str, list[np.ndarray]] = defaultdict(list)
        self.json: defaultdict[str, list[bytes]] = defaultdict(list)
        self.json_steps = _JsonSteps()

    def add(self, topic: str, encoding: str, payloads: list[bytes]) -> None:
        if schema.is_raw_topic(topic) or topic in schema.VIEW_TOPICS:
            return  # kept in the file for Foxglove and lfbl-import, not read here
        if encoding == "cdr" and topic in schema.MESSAGE_OF:
            try:
                self.records[topic].append(cdr.decode(schema.MESSAGE_OF[topic], payloads))
            except cdr.CdrError as err:
                raise LogFormatError(f"messages do not match the lfbl log format ({err})") from None
        elif topic == schema.STEP_TOPIC:
            self.json_steps.add(payloads)
        else:
            self.json[topic] += payloads

    def frame(self, message: schema.Message) -> pl.DataFrame:
        """A per-step topic as a flat frame (``xi_ref.p_x``), from CDR or (formats 1–2) JSON."""
        if parts := self.records.pop(message.topic, None):  # freed as the frame is built
            return cdr.frame(message, parts)
        frame = _frame(self.json[message.topic], message.polars_schema)
        return frame.unnest([m.name for m in message.members if isinstance(m, schema.Group)], separator=".")

    def steps(self) -> pl.DataFrame:
        """The step rows, a recorded car's measured signals in their columns (null where not measured)."""
        legacy = self.json_steps.frame()  # empty but for formats 1–2; ends the worker thread
        if not self.records[schema.STEP_TOPIC]:
            return legacy
        steps = self.frame(schema.STEP_MESSAGE)
        names = {name: schema.column("measured", name) for name in schema.MEASURED_GROUPS["measured"]}
        if not self.records[schema.MEASURED_TOPIC]:  # a collected log: the columns, null
            return steps.with_columns(pl.lit(None, pl.Float64).alias(c) for c in names.values()).select(
                legacy.columns
            )
        measured = self.frame(schema.MEASURED_MESSAGE).rename(names)
        measured = measured.with_columns(pl.col(schema.columns("measured")).fill_nan(None))
        joined = steps.join(measured, on=["episode", "step"], how="left", maintain_order="left")
        return joined.select(legacy.columns)


def scan_file(path: Path) -> tuple[_Payloads, dict[str, dict[str, str]], SalvageReport]:
    """Read every record that passes its checks: messages by topic, metadata, the report."""
    report = SalvageReport(file_size=path.stat().st_size)
    payloads = _Payloads()
    try:
        metadata = _scan_records(path, report, payloads)
        report.file_size = max(report.file_size, path.stat().st_size)  # it may have grown while read
    except BaseException:
        payloads.json_steps.frame()  # the worker thread always ends, also when the scan raised
        raise
    return payloads, _checked_metadata(metadata, report), report


def _fixed_topic(channel_id: int, metadata: dict[str, dict[str, str]]) -> tuple[str, str] | None:
    """(topic, message encoding) of a channel whose record was lost: fixed since format 2."""
    version = metadata.get("lfbl.format", {}).get("version")
    topic = schema.TOPIC_OF_CHANNEL.get(channel_id)
    if version in (None, "1") or topic is None:
        return None
    return topic, schema.TOPICS[topic].message_encoding if version != "2" else "json"


def infer_format(channels: dict[int, Channel], schemas: dict[int, Schema], metadata: dict) -> str | None:
    """The format a log's channels and metadata show, for one whose ``lfbl.format`` record was lost:
    3 (ROS 2 lfbl types), 2 (lfbl's JSON titles, CRC'd metadata), 1 (no CRCs), None (not lfbl's)."""
    names = {schemas[c.schema_id].name for c in channels.values() if c.schema_id in schemas}
    if names & {spec.name for spec in schema.TOPICS.values() if spec.message_encoding == "cdr"}:
        return "3"
    if names & set(schema.LEGACY_TITLES.values()):
        return "2" if any("crc32" in values for values in metadata.values()) else "1"
    return None


def rebuild_format(metadata: dict, channels: dict, schemas: dict, report: ScanReport) -> None:
    """Put back a lost ``lfbl.format`` record from what the channels show (marked ``rebuilt``)."""
    if "lfbl.format" in metadata or (version := infer_format(channels, schemas, metadata)) is None:
        return
    rebuilt = {"version": version, "rebuilt": "true"}
    metadata["lfbl.format"] = {**rebuilt, "crc32": metadata_crc("lfbl.format", rebuilt)}
    report.damage.append(f"its 'lfbl.format' record is lost: read as format {version}, as its channels show")


def _keep_first_intact(metadata: dict[str, dict[str, str]], record: Metadata) -> None:
    """Every metadata record is written twice: keep the first copy with its CRC key (the scan has
    checked it), as ``recover`` does, so a damaged second copy whose key was garbled (which the scan
    cannot check) never replaces an intact first one."""
    values = dict(record.metadata)
    held = metadata.get(record.name)
    if held is None or ("crc32" not in held and "crc32" in values):
        metadata[record.name] = values


def _scan_records(path: Path, report: SalvageReport, payloads: _Payloads) -> dict[str, dict[str, str]]:
    """The scan's loop: hands each chunk's messages to ``payloads`` by topic (those of a channel not
    yet known wait for the end); returns the metadata records as read (their CRC keys still in).

    Channels and schemas are taken from the data section; the summary's copies only fill in those a
    damaged chunk took away (never replace one already read)."""
    metadata: dict[str, dict[str, str]] = {}
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    waiting: dict[int, list[bytes]] = {}
    outside = 0
    for _, record in checked_file_records(path, report, grouped=True):
        if isinstance(record, ChunkPayloads):
            for channel_id, data in record.by_channel.items():
                if (channel := channels.get(channel_id)) is not None:
                    payloads.add(channel.topic, channel.message_encoding, data)
                else:
                    waiting.setdefault(channel_id, []).extend(data)
        elif isinstance(record, Message):  # outside any chunk: lfbl writes none (a flipped opcode)
            outside += 1
        elif isinstance(record, Schema):
            schemas.setdefault(record.id, record)
        elif isinstance(record, Channel) and record.id not in channels:
            _check_channel(path, record, schemas)
            channels[record.id] = record
        elif isinstance(record, Metadata):
            _keep_first_intact(metadata, record)
    if report.records == 0:
        raise LogFormatError(f"{path} holds no readable MCAP records; give a log written by lfbl-collect")
    if outside:
        report.damage.append(
            f"{outside} message record(s) outside any chunk, which lfbl never writes, dropped"
        )
    rebuild_format(metadata, channels, schemas, report)
    orphans = 0
    for channel_id, data in waiting.items():
        channel = channels.get(channel_id)
        known = (channel.topic, channel.message_encoding) if channel else _fixed_topic(channel_id, metadata)
        if known is None:
            orphans += len(data)
        else:
            payloads.add(*known, data)
    if orphans:
        report.damage.append(f"{orphans} messages whose channel definition was lost, dropped")
    return metadata


def _frame(lines: list[bytes], polars_schema: pl.Schema) -> pl.DataFrame:
    if not lines:
        return pl.DataFrame(schema=polars_schema)
    try:
        return pl.read_ndjson(b"\n".join(lines), schema=polars_schema)
    except pl.exceptions.PolarsError as err:  # only a file from another writer gets here
        raise LogFormatError(f"messages do not match the lfbl log format ({first_line(err)})") from None


def _joined(steps: pl.DataFrame, topic: pl.DataFrame) -> pl.DataFrame:
    """``steps`` with a per-step topic's columns (null where it has no message); a topic with no
    message at all adds its columns as nulls without a join (a join copies every column)."""
    if topic.height == 0:
        columns = (pl.lit(None, dtype).alias(name) for name, dtype in topic.schema.items())
        return steps.with_columns(c for c in columns if c.meta.output_name() not in ("episode", "step"))
    return steps.join(topic, on=["episode", "step"], how="left", maintain_order="left")


def decode_payloads(payloads: _Payloads) -> tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame]:
    steps = payloads.steps()
    episodes = _frame(payloads.json[schema.EPISODE_TOPIC], schema.episode_polars_schema())
    episodes = episodes.unnest("final", "goal", separator=".").unnest(
        [f"final.{g}" for g in schema.FINAL_GROUPS], separator="."
    )
    ends = episodes.select("episode", (pl.col("steps") - 1).alias("step"), "terminated", "truncated")
    steps = _joined(steps, ends)
    for message in (schema.REFERENCE_MESSAGE, schema.CARRACING_MESSAGE):
        steps = _joined(steps, payloads.frame(message))
    steps = steps.with_columns(
        pl.col("terminated").fill_null(False),
        pl.col("truncated").fill_null(False),
        pl.col("episode").is_in(episodes["episode"].implode()).alias("complete"),
    )
    tracks = _frame(payloads.json[schema.TRACK_TOPIC], schema.track_polars_schema())
    return steps, episodes, tracks


def check_format(path: Path, metadata: dict[str, dict[str, str]], report: SalvageReport) -> None:
    version = metadata.get("lfbl.format", {}).get("version")
    if version is None:
        why = (
            "its 'lfbl.format' metadata record is damaged"
            if report.damage
            else "it was not written by lfbl-collect"
        )
        raise LogFormatError(f"{path} has no 'lfbl.format' metadata: {why}")
    if version not in schema.READABLE_VERSIONS:
        raise LogFormatError(
            f"{path} is lfbl log format {version}; this lfbl reads formats "
            + ", ".join(schema.READABLE_VERSIONS)
        )


def episodes_lost(steps: pl.DataFrame, episodes: pl.DataFrame, metadata: dict) -> tuple[list[int], list[int]]:
    """(partial, lost): episodes with only some of their steps or no end message, and episodes the
    writer recorded that are missing altogether (it writes the range it holds in its metadata)."""
    counts = steps.group_by("episode").len()
    ends = episodes.select("episode", "steps").join(counts, on="episode", how="full", coalesce=True)
    partial = ends.filter(pl.col("steps").is_null() | (pl.col("steps") != pl.col("len").fill_null(0)))
    partial = partial.filter(pl.col("len").is_not_null())["episode"].sort().to_list()
    present = set(ends["episode"].to_list())
    first = int(metadata.get("lfbl.format", {}).get("first_episode", min(present, default=0)))
    written = metadata.get("lfbl.end", {}).get("episodes")
    last = first + int(written) if written is not None else max(present, default=first - 1) + 1
    return partial, sorted(set(range(first, last)) - present)
