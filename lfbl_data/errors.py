"""The base of every error lfbl reports to a user as one line (see :mod:`lfbl_data.cli`)."""


class LfblError(Exception):
    """Bad input the user can fix: the message names the problem and the fix."""
