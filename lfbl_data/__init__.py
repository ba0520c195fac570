"""lfbl_data: the log format every lfbl stage shares (schema, MCAP writer and reader, polars frames,
the linear reference model and the discrete LFBL loss). It imports nothing else of the project."""

from lfbl_data.config import ConfigError, load_config
from lfbl_data.encode import EpisodeBatch
from lfbl_data.folder import read_log
from lfbl_data.linear import discrete_reference, lfbl_loss, xi
from lfbl_data.reader import Log
from lfbl_data.records import LogFormatError, LogSalvageWarning
from lfbl_data.recover import recover
from lfbl_data.writer import LogWriter

__all__ = [
    "ConfigError",
    "EpisodeBatch",
    "Log",
    "LogFormatError",
    "LogSalvageWarning",
    "LogWriter",
    "discrete_reference",
    "lfbl_loss",
    "load_config",
    "read_log",
    "recover",
    "xi",
]
