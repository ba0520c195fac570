"""The base of every error lfbl reports to a user as one line (see :mod:`lfbl_data.cli`)."""


class LfblError(Exception):
    """Bad input the user can fix: the message names the problem and the fix."""


def first_line(err: BaseException, limit: int = 120) -> str:
    """The first line of a library's error message (its name when the message is empty), for quoting
    in a one-line error: torch, onnxruntime and polars write messages of many lines."""
    lines = str(err).strip().splitlines()
    return (lines[0] if lines else type(err).__name__)[:limit]
