"""One writer per output file: exclusive ``.part`` files, no silent overwrite, atomic publication.

Every file a command writes is first created as ``NAME.part`` with ``O_EXCL``, so a second command
aimed at the same output is refused at once instead of interleaving its records with the first's; the
finished file is then moved to ``NAME`` in one step, refusing to replace an existing file unless the
user asked for it.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

UNBOUNDED_CHUNK = 1 << 62
"""An MCAP chunk size no episode reaches: chunks then end only where the writer flushes (at every
episode's end), so each episode is one chunk and a cut or a bad CRC costs at most that episode."""


@contextlib.contextmanager
def naming(path: Path | str) -> Iterator[None]:
    """An OSError of a write to ``path`` carries its file name (``write()`` on an open file names
    none), so the one-line error says which file the disk refused."""
    try:
        yield
    except OSError as err:
        if err.filename is not None:
            raise
        raise OSError(err.errno, err.strerror or str(err), str(path)) from None


def write_text(path: Path, text: str) -> None:
    """``path.write_text(text)``, a refused write naming the file (:func:`naming`)."""
    with naming(path):
        Path(path).write_text(text)


def part_path(path: Path) -> Path:
    return path.with_name(path.name + ".part")


def file_in_the_way(folder: Path) -> Path | None:
    """The file that stands where ``folder``, or the nearest of its parents that exists, must be a
    folder (None: nothing stops ``folder`` being made)."""
    for existing in (folder, *folder.parents):
        if existing.exists():
            return None if existing.is_dir() else existing
    return None


def check_parents(path: Path) -> None:
    """Refuse an output under a file (the folder it goes in cannot be made where a file stands) or at
    or under a symbolic link to nothing (a loop of links, or one whose target is gone)."""
    for link in (Path(path), *Path(path).parents):
        if link.is_symlink() and not link.exists():
            raise FileNotFoundError(
                f"{link} is a symbolic link to {os.readlink(link)!r}, which does not exist (or loops back): "
                f"remove the link or make its target, or give another output path"
            )
    if (blocker := file_in_the_way(Path(path).parent)) is not None:
        raise NotADirectoryError(
            f"{blocker} is a file, so {path} cannot be made inside it: give an output path in a folder"
        )


def check_output(path: Path, overwrite: bool) -> None:
    """Refuse an output that exists (unless ``overwrite``), is under a file, or is being written by
    another command."""
    check_parents(path)
    if path.is_dir():
        raise FileExistsError(f"{path} is a folder: give a file name ending in .mcap")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists: give another --out, or --overwrite to replace it")
    if part_path(path).exists():
        raise FileExistsError(
            f"{part_path(path)} exists: another command is writing {path.name}, or one was killed while "
            f"writing it (rescue it with 'lfbl-collect recover {part_path(path)} OUT.mcap', or delete it)"
        )


def exclusive_part(path: Path) -> Path:
    """Create ``path.part`` exclusively and return its path (the caller opens it for writing)."""
    part = part_path(path)
    part.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.close(os.open(part, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
    except FileExistsError:
        check_output(path, overwrite=True)  # raises, naming the other writer's file
        raise
    return part


def publish(part: Path, path: Path, overwrite: bool) -> None:
    """Move a finished ``part`` to ``path`` atomically; without ``overwrite`` an existing ``path``
    (e.g. finished meanwhile by another command) is left alone and the part kept."""
    if overwrite:
        os.replace(part, path)
        return
    try:
        os.link(part, path)  # fails if path exists: no window in which one file replaces another
    except FileExistsError:
        raise FileExistsError(
            f"{path} appeared while this command wrote it; this command's output is kept as {part}"
        ) from None
    except OSError:  # a file system without hard links: check, then move (a small race remains)
        if path.exists():
            raise FileExistsError(
                f"{path} appeared while this command wrote it; output kept as {part}"
            ) from None
        os.replace(part, path)
        return
    os.unlink(part)


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or ±inf float replaced by None: JSON has no such numbers (Python's
    bare ``NaN`` is not JSON), and a missing number reads as null everywhere."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):  # numpy scalars (an int64 count) are not JSON numbers
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def sha256_of(files: list[Path], names: bool = False) -> str:
    """SHA-256 over the bytes of ``files`` in order (with each file's name first, ``names``)."""
    digest = hashlib.sha256()
    for file in files:
        if names:
            digest.update(file.name.encode())
        with open(file, "rb") as f:
            while block := f.read(1 << 22):
                digest.update(block)
    return digest.hexdigest()
