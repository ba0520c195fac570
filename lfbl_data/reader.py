"""Read lfbl MCAP logs into polars frames, salvaging files that a crash cut short.

:func:`read_log` reads one file (its records checked and decoded by :mod:`lfbl_data.records`), a
folder of logs of one run as one log, and keeps a Parquet copy of what it read in a cache folder.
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
    files, logs = _readable_logs(files, cache_dir)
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
    steps, episodes, tracks, partial, lost = [], [], [], [], []
    offset = 0
    for f, log, numbers in zip(files, logs, ids, strict=True):
        shift = pl.col("episode") + offset if overlap else pl.col("episode")
        steps.append(log.steps.with_columns(shift))
        episodes.append(log.episodes.with_columns(shift, pl.lit(f.name).alias("source")))
        tracks.append(log.tracks.with_columns(shift))
        partial += [e + (offset if overlap else 0) for e in log.salvage.partial_episodes]
        lost += [e + (offset if overlap else 0) for e in log.salvage.lost_episodes]
        offset += max(numbers, default=-1) + 1
    reports = [log.salvage for log in logs]
    salvage = SalvageReport(
        file_size=sum(r.file_size for r in reports),
        bytes_read=sum(r.bytes_read for r in reports),
        complete=all(r.complete for r in reports),
        records=sum(r.records for r in reports),
        partial_episodes=sorted(partial),
        lost_episodes=sorted(lost),
        damage=[f"{f.name}: {d}" for f, r in zip(files, reports, strict=True) for d in r.damage],
        bad_indexes=[at for r in reports for at in r.bad_indexes],
        unindexed=sum(r.unindexed for r in reports),
    )
    metadata = {**logs[0].metadata, "lfbl.sources": {"files": json.dumps([f.name for f in files])}}
    return Log(
        steps=_in_order(pl.concat(steps, rechunk=False)),
        episodes=pl.concat(episodes).sort("episode", maintain_order=True),
        metadata=metadata,
        salvage=salvage,
        tracks=pl.concat(tracks).sort("episode", maintain_order=True),
    )


def _readable_logs(files: list[Path], cache_dir) -> tuple[list[Path], list[Log]]:
    """The folder's files that read as lfbl logs, and their logs; one that does not (another
    program's file, or one damaged past reading) is skipped with a warning naming it, so one bad file
    of many does not lose the rest.

    Raises:
        LogFormatError: no file of the folder reads (the first one's reason).
    """
    kept, logs, refused = [], [], []
    for f in files:
        try:
            logs.append(read_log(f, cache_dir))
            kept.append(f)
        except (LogFormatError, FileNotFoundError, IsADirectoryError) as err:  # a dangling link, a folder
            refused.append((f, err))
    if not logs:
        raise refused[0][1]
    for f, err in refused:
        warnings.warn(
            f"skipped {f.name}, which does not read as an lfbl log: {err}", LogSalvageWarning, stacklevel=3
        )
    return kept, logs


def _in_order(steps: pl.DataFrame) -> pl.DataFrame:
    """The steps by episode, then step; sorted (a copy of every column) only where the files' episodes
    interleave: a fan-out's files hold consecutive episode ranges, so their concatenation is in order."""
    episode, step = steps["episode"], steps["step"]
    new_episode = episode.diff().fill_null(1)
    ordered = ((new_episode > 0) | ((new_episode == 0) & (step.diff().fill_null(1) > 0))).all()
    return steps if ordered else steps.sort("episode", "step", maintain_order=True)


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
        log.steps.write_parquet(cached["steps"])
        log.episodes.write_parquet(cached["episodes"])
        log.tracks.write_parquet(cached["tracks"])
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
