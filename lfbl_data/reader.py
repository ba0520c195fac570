"""Read lfbl MCAP logs into polars frames, salvaging files that a crash cut short.

:func:`read_log_file` reads one file (its records checked and decoded by :mod:`lfbl_data.records`)
and keeps a Parquet copy of what it read in a cache folder; :mod:`lfbl_data.folder` reads a folder.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import polars as pl

from lfbl_data import schema
from lfbl_data.errors import first_line
from lfbl_data.files import file_in_the_way
from lfbl_data.records import (
    LogFormatError,
    LogSalvageWarning,
    SalvageReport,
    check_format,
    decode_payloads,
    episodes_lost,
    scan_file,
)
from lfbl_data.run_info import RUN_RECORD, RunInfo, RunInfoError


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
    def run(self) -> RunInfo:
        """What the log was recorded with (its ``lfbl.run`` metadata, typed).

        Raises:
            RunInfoError: the record is missing or malformed.
        """
        if RUN_RECORD not in self.metadata:
            raise RunInfoError(f"the log has no '{RUN_RECORD}' metadata: record it with lfbl-collect")
        return RunInfo.from_metadata(self.metadata[RUN_RECORD])

    @property
    def plant_kind(self) -> str:
        """``bicycle`` or ``carracing`` (``unknown`` without an ``lfbl.run`` record)."""
        return self.metadata.get(RUN_RECORD, {}).get("plant_kind", "unknown")

    @property
    def dt(self) -> float:
        """The plant step [s] the collector recorded."""
        return self.run.dt


def read_log_file(path: str | Path, cache_dir: str | Path | None = None) -> Log:
    """Read one lfbl log file (:func:`lfbl_data.folder.read_log` reads a file or a folder).

    Args:
        path: an ``.mcap`` file written by :class:`~lfbl_data.writer.LogWriter` (a ``.part`` file left
            by a killed collector is read too, with a :class:`LogSalvageWarning`).
        cache_dir: where to keep a Parquet copy of the decoded frames; it is used while the log's size
            and modification time are unchanged and rebuilt otherwise. Cut files are never cached.

    Raises:
        LogFormatError: the file is not an lfbl log, or holds a topic the format does not know.
    """
    path = Path(path)
    check_source_file(path)
    if cache_dir is not None and (blocker := file_in_the_way(Path(cache_dir))) is not None:
        raise NotADirectoryError(f"the cache folder {cache_dir} cannot be made: {blocker} is a file")
    cached = _cache_paths(path, cache_dir) if cache_dir is not None else None
    if cached is not None and (log := _load_cache(path, cached)) is not None:
        return log
    try:
        payloads, metadata, report = scan_file(path)
        check_format(path, metadata, report)
        steps, episodes, tracks = decode_payloads(payloads)
    except LogFormatError as err:
        raise LogFormatError(str(err) if str(path) in str(err) else f"{path}: {err}") from None
    report.partial_episodes, report.lost_episodes = episodes_lost(steps, episodes, metadata)
    if report.partial_episodes:
        steps = steps.with_columns(pl.col("complete") & ~pl.col("episode").is_in(report.partial_episodes))
    recovered = metadata.get("lfbl.recovered", {})
    if not report.complete or report.damage or report.lost_episodes or report.bad_indexes:
        warnings.warn(report.describe(path, recovered.get("source")), LogSalvageWarning, stacklevel=2)
    elif (lost := recovered_losses(recovered)) is not None:
        warnings.warn(f"{path} {lost}", LogSalvageWarning, stacklevel=2)
    log = Log(steps=steps, episodes=episodes, metadata=metadata, salvage=report, tracks=tracks)
    if cached is not None and report.complete and not report.damage and not report.bad_indexes:
        _store_cache(path, cached, log)
    return log


def recovered_losses(recovered: dict[str, str]) -> str | None:
    """What a log rewritten by ``recover`` lost beyond whole episodes (which the reader checks
    itself), from its ``lfbl.recovered`` record: chunks dropped (e.g. an imported source's raw
    messages). None: nothing, or not recovered."""
    dropped = int(recovered.get("dropped", "0") or 0)
    if not dropped:
        return None
    return (
        f"was recovered from {recovered.get('source', 'a damaged log')} without {dropped} damaged chunk(s) "
        "or stretch(es): every episode it holds is whole, but what those held besides (an imported "
        "source's raw messages) is not in this file"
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
    """Write the Parquet cache; one the disk refuses (full, a file-size limit) is removed with a
    warning, and the log, already read, is used as it is: a cache only saves the next read."""
    meta = {"fingerprint": _fingerprint(path), "metadata": log.metadata, "salvage": log.salvage.__dict__}
    try:
        cached["meta"].parent.mkdir(parents=True, exist_ok=True)
        # lz4: about half of zstd's (polars' default) time to write, 10 % larger (0.17 against 0.31 s per
        # 10⁶ bicycle steps, benchmarks/bench_folder_read.py): a fleet's first pass writes one copy a file
        for name, frame in (("steps", log.steps), ("episodes", log.episodes), ("tracks", log.tracks)):
            frame.write_parquet(cached[name], compression="lz4")
        # Written last: a cache interrupted before this point is simply not found next time.
        cached["meta"].write_text(json.dumps(meta))
    except (OSError, pl.exceptions.PolarsError) as err:
        for file in cached.values():
            file.unlink(missing_ok=True)
        warnings.warn(
            f"the read cache of {path} could not be written in {cached['meta'].parent} ({first_line(err)}); "
            "read without it (free space there, or give another cache folder)",
            stacklevel=3,
        )


def check_source_file(path: Path, what: str = "log file") -> None:
    """Refuse a source (``what``) that is not a regular file, saying what it is instead.

    Raises:
        FileNotFoundError, IsADirectoryError, LogFormatError: naming what the path is.
    """
    import stat

    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        if path.is_symlink():
            raise FileNotFoundError(f"'{path}' is a symbolic link to nothing: point it at a {what}") from None
        raise FileNotFoundError(f"{what} '{path}' does not exist") from None
    except OSError as err:  # ELOOP, ENAMETOOLONG, EACCES on a parent
        raise FileNotFoundError(
            f"'{path}' cannot be opened ({err.strerror}): give the path of a {what}"
        ) from None
    if stat.S_ISDIR(mode):
        raise IsADirectoryError(f"'{path}' is a folder: give one log file (each .mcap or .mcap.part in it)")
    if not stat.S_ISREG(mode):
        kind = (
            "a FIFO"
            if stat.S_ISFIFO(mode)
            else "a device"
            if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
            else "a socket"
        )
        raise LogFormatError(f"'{path}' is {kind}, not a file: give the path of a {what}")
