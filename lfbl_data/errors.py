"""The base of every error lfbl reports to a user as one line (see :mod:`lfbl_data.cli`)."""

import errno
import os
import sys


class LfblError(Exception):
    """Bad input the user can fix: the message names the problem and the fix."""


class LfblWarning(UserWarning):
    """Something the user should know that does not stop the command (printed by the commands as
    ``prog: warning: message``, one line)."""


def first_line(err: BaseException, limit: int = 120) -> str:
    """The first line of a library's error message (its name when the message is empty), for quoting
    in a one-line error: torch, onnxruntime and polars write messages of many lines."""
    lines = str(err).strip().splitlines()
    return (lines[0] if lines else type(err).__name__)[:limit]


ADVICE = {
    errno.ENOSPC: "free space, or write to another disk",
    errno.EDQUOT: "free space within your quota, or write to another disk",
    errno.EROFS: "the folder is on a read-only mount: write to another folder",
    errno.EFBIG: "the file outgrew the file-size limit (ulimit -f): raise it, or write less",
    errno.EIO: "check the disk (free space, the file-size limit ulimit -f, the mount), then run again",
}
"""What to do about the OSErrors a machine raises (any other gets its own message and the file)."""


def os_error_line(err: OSError) -> str:
    """One line for an OSError: what failed, on which file, and what to do."""
    what = err.strerror or type(err).__name__
    where = f" on {err.filename}" if err.filename else ""
    return f"{what}{where}: {os_advice(err)}"


def os_advice(err: OSError) -> str:
    """What to do about an OSError of the machine."""
    return ADVICE.get(err.errno, "check the path and its permissions, then run the command again")


def exit_without_working_folder() -> None:
    """Exit with one line when the shell's current folder was deleted: torch's libraries abort with
    "Intel oneMKL FATAL ERROR" there, and every relative path would fail. Called before torch loads."""
    try:
        os.getcwd()
    except FileNotFoundError:
        prog = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "lfbl"
        print(
            f"{prog}: error: the current folder no longer exists (deleted or moved): cd to one that does",
            file=sys.stderr,
        )
        sys.exit(2)
