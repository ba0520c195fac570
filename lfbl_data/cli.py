"""What every lfbl command shares: one clear error line instead of a traceback, and argument helpers."""

from __future__ import annotations

import argparse
import sys
import typing
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lfbl_data.config import describe
from lfbl_data.errors import LfblError, LfblWarning, os_error_line

USER_ERRORS = (
    LfblError,
    FileNotFoundError,
    FileExistsError,
    IsADirectoryError,
    NotADirectoryError,
    PermissionError,
)
"""What a user can fix: reported as one line. Anything else is a bug and keeps its traceback."""


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error (argparse prints the whole usage first), and the same exit code 2."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def add_argument(self, *args: Any, **kwargs: Any) -> argparse.Action:
        if kwargs.get("type") is Path:  # Path("") is the current folder: an empty argument is a slip
            kwargs["type"] = given_path
        return super().add_argument(*args, **kwargs)


def given_path(text: str) -> Path:
    """A path argument; an empty one (an unset shell variable) is refused, not read as '.'."""
    if not text.strip():
        raise argparse.ArgumentTypeError("is empty: give a file or folder name (an unset shell variable?)")
    return Path(text)


def run_command(prog: str, main: Callable[[], int | None]) -> int:
    """Run a command's body; a user error becomes ``prog: error: message`` and exit status 2."""
    default_format = warnings.formatwarning

    def one_line(message, category, filename, lineno, line=None) -> str:
        """lfbl's own warnings as the commands' other lines; any other library's as Python writes it."""
        if issubclass(category, LfblWarning):
            return f"{prog}: warning: {' '.join(str(message).split())}\n"
        return default_format(message, category, filename, lineno, line)

    warnings.formatwarning = one_line
    try:
        return main() or 0
    except USER_ERRORS as err:
        # Python's own OSErrors read "[Errno 2] No such file or directory: 'x'": say what to do too
        raw = isinstance(err, OSError) and err.errno is not None and str(err).startswith("[Errno")
        message = os_error_line(err) if raw else str(err)
        print(f"{prog}: error: {' '.join(message.split())}", file=sys.stderr)  # one line, always
        return 2
    except BrokenPipeError:  # output piped into e.g. head, which closed early
        sys.stderr.close()
        return 0
    except OSError as err:  # the machine's, not lfbl's: a full disk, a file-size limit, a dead mount
        print(f"{prog}: error: {os_error_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = default_format


def add_config_command(
    commands: argparse._SubParsersAction,
    name: str,
    help: str,
    description: str,
    config: Any,
    example: str = "plant.l_r=1.0",
) -> argparse.ArgumentParser:
    """A subcommand whose --help lists every setting of ``config`` (from its field docstrings), with
    --config and --set (``example``: a setting of this config, for --set's help)."""
    parser = commands.add_parser(
        name,
        help=help,
        description=description,
        epilog="settings (--set KEY=VALUE, or the same keys in --config FILE.toml):\n"
        + "\n".join(describe(config)),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_arguments(parser, example)
    return parser


def add_config_arguments(parser: argparse.ArgumentParser, example: str = "plant.l_r=1.0") -> None:
    parser.add_argument("--config", metavar="FILE.toml", help="load settings from a TOML file")
    add_set_argument(parser, f"setting, e.g. --set {example} (repeatable; applied after --config)")


def add_set_argument(parser: argparse.ArgumentParser, what: str) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides``; ``what`` completes "override one …"."""
    parser.add_argument(
        "--set",
        dest="overrides",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help=f"override one {what}",
    )
