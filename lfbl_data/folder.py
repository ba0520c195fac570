"""A folder of logs of one run, read as one log: whole (:func:`read_log_folder`) or a file at a time
(:class:`LogFiles`), so a fleet's season of logs can be learned from without holding it in memory.

The first pass reads every file once (checking that they share a plant, numbering their episodes
as one log and keeping a Parquet copy of each in a cache folder); each later pass reads the copies
back, one file's frame at a time.
"""

from __future__ import annotations

import json
import sys
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import polars as pl
from tqdm import tqdm

from lfbl_data.reader import Log, read_log_file
from lfbl_data.records import LogFormatError, LogSalvageWarning, SalvageReport

SAME_RUN_KEYS = ("plant_kind", "dt", "plant", "model")
"""``lfbl.run`` metadata that every file of a folder read as one log must share."""


@dataclass
class _FileRead:
    """One file of a folder as the first pass read it: its log (steps cleared unless kept), its
    number of step rows and the episode numbers its steps hold."""

    path: Path
    log: Log
    rows: int
    numbers: set[int]
    folder: bool
    """read as one of a folder's files (not a single log file)"""

    @classmethod
    def of(cls, path: Path, log: Log, keep_steps: bool, folder: bool) -> _FileRead:
        numbers = set(log.steps["episode"].unique().to_list()) | set(log.episodes["episode"].to_list())
        rows = log.steps.height
        if not keep_steps:
            log = Log(log.steps.clear(), log.episodes, log.metadata, log.salvage, log.tracks)
        return cls(path, log, rows, numbers, folder)


@dataclass
class LogFiles:
    """The readable logs of a folder (or one file) and what a pass over them needs: the shared
    metadata, every episode's row, and each file's shift of its episode numbers.

    Episode numbers are kept when the files' numbers do not overlap (a fan-out numbers its episodes
    across files) and renumbered file after file otherwise. ``episodes`` gains a ``source`` column (the
    file name) for a folder; ``metadata`` is the first file's, plus ``lfbl.sources`` listing the files.
    """

    files: list[Path]
    shifts: list[int]
    metadata: dict[str, dict[str, str]]
    episodes: pl.DataFrame
    tracks: pl.DataFrame
    salvage: SalvageReport
    step_episodes: list[int]
    """every episode number with a step in the log (sorted), partial episodes included"""
    rows: int
    """step rows in all files"""
    cache_dir: Path | None = None

    @classmethod
    def open(cls, path: Path, cache_dir: Path | None = None, progress: bool = False) -> LogFiles:
        """Read every log of ``path`` (a folder, or one file) once: the first pass. Each file's steps
        are let go after it is read (a later pass reads them back from ``cache_dir``'s copies).

        Raises:
            FileNotFoundError: the folder holds no .mcap files.
            LogFormatError: no file reads, or the files were recorded with different plants, models
                or steps.
        """
        return cls._of(_read_files(Path(path), cache_dir, progress, keep_steps=False), cache_dir)

    @classmethod
    def _of(cls, reads: list[_FileRead], cache_dir: Path | None) -> LogFiles:
        files, logs = [r.path for r in reads], [r.log for r in reads]
        _check_same_run(files, logs)
        overlap = sum(len(r.numbers) for r in reads) != len(set().union(*(r.numbers for r in reads)))
        shifts, offset = [], 0
        for r in reads:
            shifts.append(offset if overlap else 0)
            offset += max(r.numbers, default=-1) + 1
        pairs = list(zip(reads, shifts, strict=True))
        metadata = dict(logs[0].metadata)
        folder = reads[0].folder
        if folder:
            metadata["lfbl.sources"] = {"files": json.dumps([f.name for f in files])}
        source = lambda r: [pl.lit(r.path.name).alias("source")] if folder else []  # noqa: E731
        return cls(
            files=files,
            shifts=shifts,
            metadata=metadata,
            episodes=pl.concat(
                r.log.episodes.with_columns(pl.col("episode") + s, *source(r)) for r, s in pairs
            ).sort("episode", maintain_order=True),
            tracks=pl.concat(r.log.tracks.with_columns(pl.col("episode") + s) for r, s in pairs).sort(
                "episode", maintain_order=True
            ),
            salvage=_joined_reports(files, logs, shifts) if folder else logs[0].salvage,
            step_episodes=sorted(e + s for r, s in pairs for e in r.numbers),
            rows=sum(r.rows for r in reads),
            cache_dir=cache_dir,
        )

    def frames(
        self, episodes: set[int] | None = None, progress: bool = False, what: str = "reading"
    ) -> Iterator[pl.DataFrame]:
        """Each file's steps in turn (numbered as one log; only ``episodes`` where given), one file's
        frame in memory at a time; ``progress`` shows one bar over the pass's files."""
        wanted = pl.Series(sorted(episodes), dtype=pl.Int64) if episodes is not None else None
        bar = _bar(len(self.files), progress, what)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LogSalvageWarning)  # the first pass said it once
            for f, shift in zip(self.files, self.shifts, strict=True):
                steps = read_log_file(f, self.cache_dir).steps
                if shift:
                    steps = steps.with_columns(pl.col("episode") + shift)
                if wanted is not None:
                    steps = steps.filter(pl.col("episode").is_in(wanted.implode()))
                bar.update()
                if steps.height:
                    yield steps
        bar.close()

    @property
    def plant_kind(self) -> str:
        return self.log(pl.DataFrame()).plant_kind

    @property
    def run(self):
        """The files' ``lfbl.run`` metadata, typed (see :attr:`Log.run`)."""
        return self.log(pl.DataFrame()).run

    def log(self, steps: pl.DataFrame) -> Log:
        """A :class:`Log` of these files' metadata and episodes holding ``steps`` (e.g. a pass's
        held-out steps)."""
        return Log(steps, self.episodes, self.metadata, self.salvage, self.tracks)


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
    if Path(path).is_dir():
        return read_log_folder(Path(path), cache_dir)
    return read_log_file(path, cache_dir)


def read_log_folder(folder: Path, cache_dir: str | Path | None = None, progress: bool = False) -> Log:
    """Read every log in ``folder`` (not its subfolders) as one log, e.g. the per-worker files of a
    fanned-out collection (see :class:`LogFiles` for the numbering and metadata); a file that does
    not read as an lfbl log is skipped with a warning naming it, so one bad file of many does not
    lose the rest; ``progress`` shows one bar over the files.

    Raises:
        LogFormatError: the files were recorded with different plants, models or steps.
    """
    reads = _read_files(folder, cache_dir, progress, keep_steps=True)
    files = LogFiles._of(reads, cache_dir)
    steps = [
        r.log.steps.with_columns(pl.col("episode") + s) if s else r.log.steps
        for r, s in zip(reads, files.shifts, strict=True)
    ]
    return files.log(_in_order(pl.concat(steps, rechunk=False)))


def _read_files(path: Path, cache_dir, progress: bool, keep_steps: bool) -> list[_FileRead]:
    """The first pass over a folder's files (or one file): those that do not read as lfbl logs
    (another program's file, one damaged past reading) are skipped with a warning naming each.

    Raises:
        FileNotFoundError: a folder without .mcap files.
        LogFormatError: no file of the folder reads (the first one's reason).
    """
    if not path.is_dir():
        return [_FileRead.of(path, read_log_file(path, cache_dir), keep_steps=True, folder=False)]
    files = sorted(path.glob("*.mcap")) + sorted(path.glob("*.mcap.part"))
    if not files:
        raise FileNotFoundError(f"log folder '{path}' holds no .mcap files")
    reads, refused = [], []
    with _bar(len(files), progress, f"reading {path.name}") as bar:
        for f in files:
            try:
                reads.append(_FileRead.of(f, read_log_file(f, cache_dir), keep_steps, folder=True))
            except (LogFormatError, FileNotFoundError, IsADirectoryError) as err:  # a dangling link, a folder
                refused.append((f, err))
            bar.update()
    if not reads:
        raise refused[0][1]
    for f, err in refused:
        warnings.warn(
            f"skipped {f.name}, which does not read as an lfbl log: {err}", LogSalvageWarning, stacklevel=4
        )
    return reads


BAR_FROM_FILES = 10
"""A pass shows its progress bar over a folder of at least this many files (fewer read in moments)."""


def _bar(total: int, progress: bool, what: str) -> tqdm:
    shown = progress and total >= BAR_FROM_FILES
    return tqdm(total=total, unit="file", desc=what, disable=not shown, file=sys.stderr)


def _check_same_run(files: list[Path], logs: list[Log]) -> None:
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


def _joined_reports(files: list[Path], logs: list[Log], shifts: list[int]) -> SalvageReport:
    reports = [log.salvage for log in logs]
    pairs = list(zip(reports, shifts, strict=True))
    return SalvageReport(
        file_size=sum(r.file_size for r in reports),
        bytes_read=sum(r.bytes_read for r in reports),
        complete=all(r.complete for r in reports),
        records=sum(r.records for r in reports),
        partial_episodes=sorted(e + s for r, s in pairs for e in r.partial_episodes),
        lost_episodes=sorted(e + s for r, s in pairs for e in r.lost_episodes),
        damage=[f"{f.name}: {d}" for f, r in zip(files, reports, strict=True) for d in r.damage],
        bad_indexes=[at for r in reports for at in r.bad_indexes],
        unindexed=sum(r.unindexed for r in reports),
    )


def _in_order(steps: pl.DataFrame) -> pl.DataFrame:
    """The steps by episode, then step; sorted (a copy of every column) only where the files' episodes
    interleave: a fan-out's files hold consecutive episode ranges, so their concatenation is in order."""
    episode, step = steps["episode"], steps["step"]
    new_episode = episode.diff().fill_null(1)
    ordered = ((new_episode > 0) | ((new_episode == 0) & (step.diff().fill_null(1) > 0))).all()
    return steps if ordered else steps.sort("episode", "step", maintain_order=True)
