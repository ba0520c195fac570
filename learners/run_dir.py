"""A learner's output folder: resolved config, metrics.csv, evaluation and the exported correction."""

from __future__ import annotations

import csv
import fcntl
import json
from pathlib import Path
from typing import Any, TextIO

from lfbl_data.config import to_toml
from lfbl_data.files import check_parents, json_safe

LOCK = ".lfbl-learn.lock"
"""The file whose lock a command holds while it writes a learner's folder."""


class RunDir:
    """``learn/<learner>/`` with ``config.toml``, ``metrics.csv``, ``evaluation.json`` and
    ``correction.json`` (what ``lfbl-collect bicycle --controller`` loads)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        check_parents(self.path)
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.path} is a file: --out names the learner's output folder")
        self._lock: TextIO | None = None

    def claim(self) -> None:
        """Make the folder and hold its lock for as long as this object lives, so a second command
        writing the same folder is refused instead of mixing its files with this one's. The operating
        system drops the lock with the process, also a killed one: no stale lock to delete.

        Raises:
            FileExistsError: another command (or another RunDir of this folder) holds its lock.
        """
        if self._lock is not None:
            return
        self.path.mkdir(parents=True, exist_ok=True)
        lock = open(self.path / LOCK, "a")  # closed (and the lock dropped) with this object
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            raise FileExistsError(
                f"another command is writing {self.path} (it holds {self.path / LOCK}): wait for it to "
                "finish, or give another --out"
            ) from None
        self._lock = lock

    def _file(self, name: str) -> Path:
        """The path of a file in the folder, made on the first write (a refused run leaves none)."""
        self.claim()
        return self.path / name

    def write_config(self, config: Any, **extra: Any) -> None:
        text = to_toml(config)
        if extra:
            text += "\n# inputs\n" + "".join(f"# {k} = {v}\n" for k, v in extra.items())
        self._file("config.toml").write_text(text)

    def append_metrics(self, row: dict[str, float | int], first: bool = False) -> None:
        """Append one row to metrics.csv; ``first`` starts the file anew (a new run into a folder that
        held another must not continue the old run's curve). The header comes with the first row."""
        path = self._file("metrics.csv")
        new = first or not path.exists()
        with open(path, "w" if first else "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)

    def write_json(self, name: str, data: dict) -> Path:
        path = self._file(name)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False))
        tmp.replace(path)
        return path

    @property
    def correction(self) -> Path:
        return self.path / "correction.json"
