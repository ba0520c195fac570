"""Read lfbl MCAP logs into polars frames, salvaging files that a crash cut short.

The whole file is read in one pass with mcap's :class:`~mcap.stream_reader.StreamReader` (the reader
under ``NonSeekingReader``, which never needs the summary at the end of a file and never sorts by log
time, so a file without its footer still yields every complete chunk). Step payloads are joined into
NDJSON and parsed by polars in one call against a fixed schema.
"""

from __future__ import annotations

import json
import struct
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import polars as pl
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer

from lfbl_data import schema
from lfbl_data.errors import LfblError


class LogFormatError(LfblError, ValueError):
    """A file that is not an lfbl log of a format this version reads."""


class LogSalvageWarning(UserWarning):
    """A log was cut short (a killed collector); what could be read was kept."""


@dataclass
class SalvageReport:
    """What reading a file recovered, and what it lost."""

    file_size: int
    bytes_read: int
    """Bytes up to the end of the last complete record."""
    complete: bool
    """The file ends with its footer: nothing was lost."""
    records: int = 0
    partial_episodes: list[int] = field(default_factory=list)
    error: str = ""
    """What stopped the reading of a cut file (empty for a complete one)."""
    """Episodes with steps in the file but no end message (cut mid-episode)."""

    def describe(self, path: Path | str) -> str:
        lost = self.file_size - self.bytes_read
        text = (
            f"{path} was cut short (no MCAP footer): kept {self.records} records from the first "
            f"{self.bytes_read} bytes, lost the last {lost} bytes"
        )
        if self.partial_episodes:
            text += f"; episode(s) {self.partial_episodes} are partial (their end was not recorded)"
        return text + ". Run 'lfbl-collect recover' to rewrite it as a complete file."


@dataclass
class Log:
    """A decoded log.

    Attributes:
        steps: one row per step: ``episode, step, t``, one column per message field named by its
            Foxglove path (``x.V``, ``u.accel``, ``ydot.v_x``, ...), ``clipped, speed_guard``,
            ``terminated, truncated`` (set on an episode's last step), the planner's reference
            ``xi_ref.*, v_ref.*`` (null where no plan was followed), CarRacing's ``command.*``,
            ``extra.*``, ``reward`` and ``tiles`` (null for the bicycle) and ``complete`` (the
            episode's end is in the log).
        episodes: one row per finished episode: ``episode, seed, steps, terminated, truncated``,
            the state after its last step as ``final.x.*, final.y.*, final.ydot.*`` and the end of
            the plan followed as ``goal.*`` (null without a plan).
        metadata: the MCAP metadata records, name → {key: value}.
        salvage: what was read and lost.
    """

    steps: pl.DataFrame
    episodes: pl.DataFrame
    metadata: dict[str, dict[str, str]]
    salvage: SalvageReport
    tracks: pl.DataFrame = field(default_factory=lambda: pl.DataFrame(schema=schema.track_polars_schema()))
    """CarRacing logs: one row per episode with its track (``episode, half_width, tiles, centerline``)."""

    @property
    def plant_kind(self) -> str:
        """``bicycle`` or ``carracing`` (from the ``lfbl.run`` metadata; ``unknown`` without it)."""
        return self.metadata.get("lfbl.run", {}).get("plant_kind", "unknown")

    @property
    def dt(self) -> float:
        """The plant step [s] the collector recorded in the ``lfbl.run`` metadata."""
        try:
            return float(self.metadata["lfbl.run"]["dt"])
        except (KeyError, ValueError):
            raise LogFormatError("the log's 'lfbl.run' metadata has no plant step 'dt'") from None


_READ_ERRORS = (McapError, struct.error, zstandard.ZstdError, CRCValidationError, EOFError)


def _check_channel(path: Path, channel: Channel, schemas: dict[int, Schema]) -> None:
    expected = schema.TOPIC_SCHEMAS.get(channel.topic)
    found = schemas.get(channel.schema_id)
    found_name = found.name if found else "<none>"
    if expected is None or found_name != expected["title"] or channel.message_encoding != "json":
        known = ", ".join(schema.TOPIC_SCHEMAS)
        raise LogFormatError(
            f"{path}: topic '{channel.topic}' with schema '{found_name}' ({channel.message_encoding}) "
            f"is not part of the lfbl log format {schema.FORMAT_VERSION} (known topics: {known}); "
            "write logs with lfbl-collect, or drop that topic"
        )


def _salvaged_records(stream: BinaryIO, report: SalvageReport) -> Iterator[McapRecord]:
    """Every complete record of an MCAP stream, in file order; a cut or damaged tail ends the
    iteration instead of raising, and ``report`` counts what was read (and whether it was all)."""
    try:
        for record in StreamReader(stream).records:
            yield record
            report.records += 1
            report.bytes_read = stream.tell()
        # The reader stops after the footer and the closing magic: the file is whole.
        report.complete = True
    except _READ_ERRORS as err:
        report.error = repr(err)


def _scan(path: Path) -> tuple[dict[str, list[bytes]], dict[str, dict[str, str]], SalvageReport]:
    """Read every complete record: message payloads by topic, metadata, and the salvage report."""
    payloads: dict[str, list[bytes]] = {topic: [] for topic in schema.TOPIC_SCHEMAS}
    metadata: dict[str, dict[str, str]] = {}
    schemas: dict[int, Schema] = {}
    topic_of: dict[int, str] = {}
    report = SalvageReport(file_size=path.stat().st_size, bytes_read=0, complete=False)
    with open(path, "rb") as stream:
        for record in _salvaged_records(stream, report):
            if isinstance(record, Message):
                payloads[topic_of[record.channel_id]].append(record.data)
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                _check_channel(path, record, schemas)
                topic_of[record.id] = record.topic
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
    if report.records == 0:
        raise LogFormatError(f"{path} is not an MCAP file or is empty ({report.error})")
    return payloads, metadata, report


def _frame(lines: list[bytes], polars_schema: pl.Schema) -> pl.DataFrame:
    if not lines:
        return pl.DataFrame(schema=polars_schema)
    return pl.read_ndjson(b"\n".join(lines), schema=polars_schema)


def _decode(payloads: dict[str, list[bytes]]) -> tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame]:
    steps = _frame(payloads[schema.STEP_TOPIC], schema.step_polars_schema()).unnest(
        list(schema.STEP_GROUPS), separator="."
    )
    episodes = _frame(payloads[schema.EPISODE_TOPIC], schema.episode_polars_schema())
    episodes = episodes.unnest("final", "goal", separator=".").unnest(
        [f"final.{g}" for g in schema.FINAL_GROUPS], separator="."
    )
    references = _frame(payloads[schema.REFERENCE_TOPIC], schema.reference_polars_schema()).unnest(
        list(schema.REFERENCE_GROUPS), separator="."
    )
    carracing = _frame(payloads[schema.CARRACING_TOPIC], schema.carracing_polars_schema()).unnest(
        list(schema.CARRACING_GROUPS), separator="."
    )
    ends = episodes.select("episode", (pl.col("steps") - 1).alias("step"), "terminated", "truncated")
    keys = ["episode", "step"]
    steps = (
        steps.join(ends, on=keys, how="left", maintain_order="left")
        .join(references, on=keys, how="left", maintain_order="left")
        .join(carracing, on=keys, how="left", maintain_order="left")
        .with_columns(
            pl.col("terminated").fill_null(False),
            pl.col("truncated").fill_null(False),
            pl.col("episode").is_in(episodes["episode"].implode()).alias("complete"),
        )
    )
    tracks = _frame(payloads[schema.TRACK_TOPIC], schema.track_polars_schema())
    return steps, episodes, tracks


def _check_format(path: Path, metadata: dict[str, dict[str, str]]) -> None:
    version = metadata.get("lfbl.format", {}).get("version")
    if version is None:
        raise LogFormatError(f"{path} has no 'lfbl.format' metadata: it was not written by lfbl-collect")
    if version != schema.FORMAT_VERSION:
        raise LogFormatError(
            f"{path} is lfbl log format {version}; this lfbl reads format {schema.FORMAT_VERSION}"
        )


def read_log(path: str | Path, cache_dir: str | Path | None = None) -> Log:
    """Read one lfbl log, or a folder of logs of one plant as one log.

    Args:
        path: an ``.mcap`` file written by :class:`~lfbl_data.writer.LogWriter` (a ``.part`` file left
            by a killed collector is read too, with a :class:`LogSalvageWarning`), or a folder whose
            ``*.mcap`` (and ``*.mcap.part``) files are read as one log (see :func:`read_log_folder`).
        cache_dir: where to keep a Parquet copy of the decoded frames; it is used while the log's size
            and modification time are unchanged and rebuilt otherwise. Cut files are never cached.

    Raises:
        LogFormatError: the file is not an lfbl log, or holds a topic the format does not know.
    """
    path = Path(path)
    if path.is_dir():
        return read_log_folder(path, cache_dir)
    if not path.is_file():
        raise FileNotFoundError(f"log file '{path}' does not exist")
    cached = _cache_paths(path, cache_dir) if cache_dir is not None else None
    if cached is not None and (log := _load_cache(path, cached)) is not None:
        return log
    payloads, metadata, report = _scan(path)
    _check_format(path, metadata)
    steps, episodes, tracks = _decode(payloads)
    report.partial_episodes = sorted(set(steps.filter(~pl.col("complete"))["episode"].unique().to_list()))
    if not report.complete:
        warnings.warn(report.describe(path), LogSalvageWarning, stacklevel=2)
    log = Log(steps=steps, episodes=episodes, metadata=metadata, salvage=report, tracks=tracks)
    if cached is not None and report.complete:
        _store_cache(path, cached, log)
    return log


SAME_RUN_KEYS = ("plant_kind", "dt", "plant", "model")
"""``lfbl.run`` metadata that every file of a folder read as one log must share."""


def read_log_folder(folder: Path, cache_dir: str | Path | None = None) -> Log:
    """Read every log in ``folder`` (not its subfolders) as one log, e.g. the per-worker files of a
    fanned-out collection.

    Episode numbers are kept when the files' numbers do not overlap (a fan-out numbers its episodes
    across files) and renumbered file after file otherwise. ``episodes`` gains a ``source`` column (the
    file name); ``metadata`` is the first file's, plus ``lfbl.sources`` listing the files.

    Raises:
        LogFormatError: the files were recorded with different plants, models or steps.
    """
    files = sorted(folder.glob("*.mcap")) + sorted(folder.glob("*.mcap.part"))
    if not files:
        raise FileNotFoundError(f"log folder '{folder}' holds no .mcap files")
    logs = [read_log(f, cache_dir) for f in files]
    first = logs[0].metadata.get("lfbl.run", {})
    for f, log in zip(files[1:], logs[1:], strict=True):
        run = log.metadata.get("lfbl.run", {})
        for key in SAME_RUN_KEYS:
            if run.get(key) != first.get(key):
                raise LogFormatError(
                    f"{f.name} was recorded with {key} = {run.get(key)} but {files[0].name} with "
                    f"{first.get(key)}: a folder is read as one log of one plant, so keep each plant "
                    "setting in a folder of its own"
                )
    ids = [
        set(log.steps["episode"].unique().to_list()) | set(log.episodes["episode"].to_list()) for log in logs
    ]
    overlap = sum(len(i) for i in ids) != len(set().union(*ids))
    steps, episodes, tracks, partial = [], [], [], []
    offset = 0
    for f, log, numbers in zip(files, logs, ids, strict=True):
        shift = pl.col("episode") + offset if overlap else pl.col("episode")
        steps.append(log.steps.with_columns(shift))
        episodes.append(log.episodes.with_columns(shift, pl.lit(f.name).alias("source")))
        tracks.append(log.tracks.with_columns(shift))
        partial += [e + (offset if overlap else 0) for e in log.salvage.partial_episodes]
        offset += max(numbers, default=-1) + 1
    reports = [log.salvage for log in logs]
    salvage = SalvageReport(
        file_size=sum(r.file_size for r in reports),
        bytes_read=sum(r.bytes_read for r in reports),
        complete=all(r.complete for r in reports),
        records=sum(r.records for r in reports),
        partial_episodes=sorted(partial),
        error="; ".join(f"{f.name}: {r.error}" for f, r in zip(files, reports, strict=True) if r.error),
    )
    metadata = {**logs[0].metadata, "lfbl.sources": {"files": json.dumps([f.name for f in files])}}
    return Log(
        steps=pl.concat(steps).sort("episode", "step", maintain_order=True),
        episodes=pl.concat(episodes).sort("episode", maintain_order=True),
        metadata=metadata,
        salvage=salvage,
        tracks=pl.concat(tracks).sort("episode", maintain_order=True),
    )


def _fingerprint(path: Path) -> str:
    stat = path.stat()
    return f"{stat.st_size}-{stat.st_mtime_ns}"


def _cache_paths(path: Path, cache_dir: str | Path) -> dict[str, Path]:
    base = Path(cache_dir) / path.name
    return {
        "steps": base.with_name(base.name + ".steps.parquet"),
        "episodes": base.with_name(base.name + ".episodes.parquet"),
        "tracks": base.with_name(base.name + ".tracks.parquet"),
        "meta": base.with_name(base.name + ".meta.json"),
    }


def _load_cache(path: Path, cached: dict[str, Path]) -> Log | None:
    try:
        meta = json.loads(cached["meta"].read_text())
        if meta["fingerprint"] != _fingerprint(path):
            return None
        steps = pl.read_parquet(cached["steps"])
        episodes = pl.read_parquet(cached["episodes"])
        tracks = pl.read_parquet(cached["tracks"])
    except (OSError, ValueError, KeyError, pl.exceptions.PolarsError):
        return None
    return Log(steps, episodes, meta["metadata"], SalvageReport(**meta["salvage"]), tracks)


def _store_cache(path: Path, cached: dict[str, Path], log: Log) -> None:
    cached["meta"].parent.mkdir(parents=True, exist_ok=True)
    log.steps.write_parquet(cached["steps"])
    log.episodes.write_parquet(cached["episodes"])
    log.tracks.write_parquet(cached["tracks"])
    meta = {"fingerprint": _fingerprint(path), "metadata": log.metadata, "salvage": log.salvage.__dict__}
    # Written last: a cache interrupted before this point is simply not found next time.
    cached["meta"].write_text(json.dumps(meta))


def recover(source: str | Path, target: str | Path) -> SalvageReport:
    """Rewrite a cut log as a complete, indexed MCAP file holding every record that could be read."""
    source, target = Path(source), Path(target)
    if source.resolve() == target.resolve():
        raise FileExistsError(f"recover would overwrite its input {source}: give another output path")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    report = SalvageReport(file_size=source.stat().st_size, bytes_read=0, complete=False)
    partial = target.with_name(target.name + ".part")
    with open(source, "rb") as stream, open(partial, "wb") as out:
        writer = Writer(out, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="lfbl", library="lfbl recover")
        for record in _salvaged_records(stream, report):
            if isinstance(record, Schema):
                schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                channels[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schemas[record.schema_id], record.metadata
                )
            elif isinstance(record, Message):
                writer.add_message(
                    channels[record.channel_id],
                    record.log_time,
                    record.data,
                    record.publish_time,
                    record.sequence,
                )
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
        writer.add_metadata("lfbl.recovered", {"source": str(source), "bytes_kept": str(report.bytes_read)})
        writer.finish()
    partial.replace(target)
    return report
