"""A learner's output folder: resolved config, metrics.csv, evaluation and the exported correction."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from lfbl_data.config import to_toml
from lfbl_data.files import check_parents, json_safe


class RunDir:
    """``learn/<learner>/`` with ``config.toml``, ``metrics.csv``, ``evaluation.json`` and
    ``correction.json`` (what ``lfbl-collect bicycle --controller`` loads)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        check_parents(self.path)
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.path} is a file: --out names the learner's output folder")

    def _file(self, name: str) -> Path:
        """The path of a file in the folder, made on the first write (a refused run leaves none)."""
        self.path.mkdir(parents=True, exist_ok=True)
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
