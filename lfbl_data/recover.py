"""Rewrite a cut or damaged lfbl log as a complete one.

Every record that passes its checks is kept and nothing else: a chunk that fails its CRC, a message
outside any chunk (lfbl writes none: a flipped opcode makes one of a message index) and, since format
2, a metadata record without its CRC key are left out. The output is laid out as the writer lays out
a log (:class:`~lfbl_data.mcap_file.ChunkWriter`: one chunk per episode, each topic under its own
channel id), so its message indexes, summary and data CRC are all written anew; a lost
``lfbl.format`` record is rebuilt from what the channels show, a lost format 3 channel from its fixed
id.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.records import Channel, McapRecord, Metadata, Schema

from lfbl_data import schema
from lfbl_data.files import check_parents, exclusive_part, publish
from lfbl_data.framing import RawMessage
from lfbl_data.mcap_file import ChunkWriter
from lfbl_data.reader import check_source_file
from lfbl_data.records import (
    LogFormatError,
    SalvageReport,
    checked_file_records,
    rebuild_format,
    without_crc_less,
)
from lfbl_data.run_info import RUN_RECORD
from lfbl_data.scan import metadata_crc


def recover(source: str | Path, target: str | Path, overwrite: bool = False) -> SalvageReport:
    """Rewrite ``source`` as a complete log at ``target`` from every record that passes its checks.

    Raises:
        LogFormatError: the source is not an MCAP file, or not an lfbl log.
        FileExistsError: ``target`` exists (and ``overwrite`` is not set) or is the source.
    """
    source, target = Path(source), Path(target)
    _check_paths(source, target, overwrite)
    report = SalvageReport(file_size=source.stat().st_size)
    records = [r for _, r in checked_file_records(source, report)]  # refuses a non-MCAP file first
    if report.records == 0:
        raise LogFormatError(f"{source} holds no readable MCAP records: nothing to recover")
    if not _is_lfbl(records):
        raise LogFormatError(
            f"{source} is an MCAP file but not an lfbl log (no lfbl.format or lfbl.run record, no channel "
            "of an lfbl topic and schema): recover rescues logs lfbl wrote; open this one with the program "
            "that wrote it"
        )
    schemas = {r.id: r for r in reversed(records) if isinstance(r, Schema)}  # the first copy wins
    channels = {r.id: r for r in reversed(records) if isinstance(r, Channel) and r.schema_id in schemas}
    metadata = _metadata(records, channels, schemas, report)
    messages = [r for r in records if isinstance(r, RawMessage)]  # chunked: a bare Message is garbage
    partial = exclusive_part(target)
    with open(partial, "wb") as out:
        writer = ChunkWriter(out, profile="lfbl", library="lfbl recover")
        for name, values in metadata.items():
            writer.add_metadata(name, values)
        ids = _channels(writer, messages, channels, schemas, metadata.get("lfbl.format", {}).get("version"))
        _write_chunks(writer, [m for m in messages if m.channel_id in ids])
        recovered = {
            "source": str(source),
            "bytes_kept": str(report.bytes_read),
            "skipped": str(len(report.damage)),
            "damage": "; ".join(report.damage[:3]) + ("; ..." if len(report.damage) > 3 else ""),
            "dropped": str(report.dropped),
        }
        writer.add_metadata(
            "lfbl.recovered", {**recovered, "crc32": metadata_crc("lfbl.recovered", recovered)}
        )
        writer.finish()
    publish(partial, target, overwrite)
    return report


def _metadata(
    records: list, channels: dict, schemas: dict, report: SalvageReport
) -> dict[str, dict[str, str]]:
    """Each metadata record once (the first intact copy), ``lfbl.format`` first and rebuilt if lost."""
    found: dict[str, dict[str, str]] = {}
    for record in records:
        if isinstance(record, Metadata):
            found.setdefault(record.name, dict(record.metadata))
    rebuild_format(found, channels, schemas, report)
    found = without_crc_less(found, report)
    return {name: found[name] for name in sorted(found, key=lambda n: n != "lfbl.format")}


def _channels(
    writer: ChunkWriter, messages: list[RawMessage], channels: dict, schemas: dict, version: str | None
) -> set[int]:
    """Declare the channels the kept messages use, each under its id; a format 3 channel whose record
    was lost is declared anew from its fixed id. Returns the ids declared."""
    schema_ids: dict[tuple[str, str, bytes], int] = {}
    for channel_id in sorted({m.channel_id for m in messages}):
        channel = channels.get(channel_id)
        if channel is not None:
            kept = schemas[channel.schema_id]
            spec = (kept.name, kept.encoding, kept.data)
            topic, encoding = channel.topic, channel.message_encoding
        elif version == "3" and channel_id in schema.TOPIC_OF_CHANNEL:
            topic = schema.TOPIC_OF_CHANNEL[channel_id]
            described = schema.TOPICS[topic]
            spec = (described.name, described.encoding, described.data)
            encoding = described.message_encoding
        else:
            continue  # neither its record nor a fixed id tells what it is: its messages are dropped
        if spec not in schema_ids:
            schema_ids[spec] = writer.register_schema(*spec)
        metadata = channel.metadata if channel is not None else {}  # a raw topic's fields (lfbl_data.raw)
        writer.register_channel(topic, encoding, schema_ids[spec], channel_id, metadata)
    return set(writer.channels)


def _write_chunks(writer: ChunkWriter, messages: list[RawMessage]) -> None:
    """The messages in chunks, one per episode: a chunk ends with its ``/lfbl/episode`` message."""
    topic = {i: c.topic for i, c in writer.channels.items()}
    ends = [i + 1 for i, m in enumerate(messages) if topic[m.channel_id] == schema.EPISODE_TOPIC]
    for lo, hi in zip([0, *ends], [*ends, len(messages)], strict=True):
        part = messages[lo:hi]
        if part:
            writer.add_chunk(
                np.array([m.channel_id for m in part]),
                np.array([m.log_time for m in part], dtype=np.uint64),
                [m.data for m in part],
                np.array([m.sequence for m in part]),
                np.array([m.publish_time for m in part], dtype=np.uint64),
            )


def _check_paths(source: Path, target: Path, overwrite: bool) -> None:
    check_source_file(source)
    check_parents(target)
    if target.exists() and source.resolve() == target.resolve():
        raise FileExistsError(f"recover would overwrite its input {source}: give another output path")
    if target.exists() and not overwrite:
        raise FileExistsError(
            f"{target} already exists: give another output path, or --overwrite to replace it"
        )


def _is_lfbl(records: list[McapRecord | RawMessage]) -> bool:
    """Whether any record that passed its checks marks an lfbl log: its format or run record, or a
    schema of an lfbl topic's name (one damaged record is not enough to refuse a rescue)."""
    titles = {spec.name for spec in schema.TOPICS.values()} | set(schema.LEGACY_TITLES.values())
    for record in records:
        if isinstance(record, Metadata) and record.name in ("lfbl.format", RUN_RECORD):
            return True
        if isinstance(record, Schema) and (record.name in titles or schema.is_raw_title(record.name)):
            return True
    return False
