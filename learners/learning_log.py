"""The log a learner reads: a file or a folder of them, its salvage warnings printed, and a folder
larger than memory opened to be read a file at a time (:mod:`learners.streamed`)."""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from pathlib import Path

from lfbl_data import Log, read_log
from lfbl_data.errors import LfblError


def read_learning_log(
    path: Path, prog: str = "lfbl-learn", pedal_holds: bool = False, read=None, progress: bool = False
) -> Log:
    """Read a log (a file or a folder of them, with one bar over a folder's files where ``progress``;
    ``read`` may be another reader of a path, e.g. a :class:`~lfbl_data.folder.LogFiles` pass),
    printing any salvage warning, and a ``.part`` file's (a collector killed or still writing), as one
    line on stderr.

    Raises:
        LfblError: the log was driven with random pedal holds (``pedal_holds``) and ``pedal_holds`` is
            False: on those holds the car answered the random pedal, not the law's u.
    """
    import sys
    import tomllib

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if read is not None:
            log = read(path)
        elif Path(path).is_dir():
            from lfbl_data.folder import read_log_folder

            log = read_log_folder(Path(path), progress=progress)
        else:
            log = read_log(path)
    share = 0.0
    if log.plant_kind == "carracing" and log.run.config:
        try:
            share = tomllib.loads(log.run.config).get("pedal_holds", 0.0)
        except tomllib.TOMLDecodeError:
            pass  # another version's settings: nothing to refuse on
    if share and not pedal_holds:
        raise LfblError(
            f"{path} was driven with pedal_holds = {share}: on those holds a random pedal, not the "
            "linearizing law's u, drove the car, so its steps do not measure the law; fit the pedal net "
            "on it (lfbl-learn preprocess), and learn corrections from a log collected without pedal_holds"
        )
    path = Path(path)
    parts = sorted(path.glob("*.mcap.part")) if path.is_dir() else [path] * path.name.endswith(".part")
    lines = [str(w.message) for w in caught]
    if parts:
        lines.append(
            f"{parts[0]}{f' and {len(parts) - 1} more' if len(parts) > 1 else ''}: a .part file is a log "
            "whose collector was killed or is still writing it; learning from the episodes it holds now "
            "(rescue it with lfbl-collect recover PART OUT.mcap, or wait for the collector to finish)"
        )
    for line in lines:
        print(f"{prog}: warning: {line}", file=sys.stderr)
    return log


@contextmanager
def streamed_log(path: Path, progress: bool, prog: str = "lfbl-learn"):
    """The folder ``path`` as :class:`~lfbl_data.folder.LogFiles` over a temporary Parquet spool
    (:mod:`learners.streamed`), read and warned about as :func:`read_learning_log` does."""
    import tempfile

    from lfbl_data.folder import LogFiles

    with tempfile.TemporaryDirectory(prefix="lfbl-stream-") as spool:
        yield read_learning_log(path, prog, read=lambda p: LogFiles.open(p, Path(spool), progress))
