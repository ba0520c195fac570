"""A learner's output folder: resolved config, metrics.csv, evaluation and the exported correction."""

from __future__ import annotations

import csv
import fcntl
import json
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TextIO

from lfbl_data.config import to_toml
from lfbl_data.files import check_parents, json_safe, naming

LOCK = ".lfbl-learn.lock"
"""The file whose lock a command holds while it writes a learner's folder."""

LEARNER_FILES = {
    "config.toml",
    "metrics.csv",
    "evaluation.json",
    "correction.json",
    "correction-onnx.json",
    "inputs.json",
    "policy.pt",
    "policy.pt2",
    "policy.onnx",
    "checkpoint.pt",
    "checkpoints",
    "model.pt",
    "model.pt2",
    "model.onnx",
    "tracking.csv",
    "trial.json",
    LOCK,
}
"""Every name an lfbl-learn command writes in its folder (``.tmp`` files beside them too): what
``--overwrite`` deletes, and what tells a learner's folder from any other."""

RESUMABLE = {"sac": "checkpoints/latest", "direct": "checkpoint.pt"}
"""The learners that checkpoint, and where their checkpoint is (what ``--resume`` continues from)."""

RESUME_FILES = {"checkpoint.pt", "checkpoints", "config.toml", "inputs.json", "metrics.csv", LOCK}
"""What ``--resume`` continues from: kept when a checkpointed run fails."""


def learner_of(folder: Path) -> str:
    """Which learner wrote ``folder``: its inputs.json's ``learner``, else told by its files (folders
    from before inputs.json named it)."""
    try:
        return str(json.loads((folder / "inputs.json").read_text())["learner"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    for name, entry in (*RESUMABLE.items(), ("preprocess", "model.pt")):
        if (folder / entry).exists():
            return name
    try:
        kind = json.loads((folder / "correction.json").read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        return "unknown"
    return {"structured-linear": "lstsq", "ensemble": "ensemble"}.get(kind, "unknown")


def _entries(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name != LOCK) if folder.is_dir() else []


def _ours(entry: Path) -> bool:
    return entry.name in LEARNER_FILES or entry.name.removesuffix(".tmp") in LEARNER_FILES


class RunDir:
    """``learn/<learner>/`` with ``config.toml``, ``metrics.csv``, ``evaluation.json`` and
    ``correction.json`` (what ``lfbl-collect bicycle --controller`` loads)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        check_parents(self.path)
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.path} is a file: --out names the learner's output folder")
        self._lock: TextIO | None = None
        self.started = False
        """whether this object began a new run here (:meth:`start`), not resumed one"""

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

    def check_new(self, learner: str, overwrite: bool = False) -> None:
        """Refuse a folder that a new run of ``learner`` may not write (before any work is done):
        one holding a run (finished or not, of this learner or another) unless ``overwrite``; one
        holding anything else either way, since nothing of the user's is deleted.

        Raises:
            FileExistsError: naming what the folder holds and what to do.
        """
        entries = _entries(self.path)
        if not entries:
            return
        if foreign := [e.name for e in entries if not _ours(e)]:
            raise FileExistsError(
                f"{self.path} holds files no lfbl-learn command wrote ({', '.join(foreign[:3])}): give a new "
                "or empty folder as --out"
            )
        if overwrite:
            return
        old = learner_of(self.path)
        finished = (self.path / "evaluation.json").exists()
        what = f"lfbl-learn {old} run" if old != "unknown" else "lfbl-learn run"
        resume = (
            f"continue it with --resume {self.path}, or "
            if not finished and old == learner and learner in RESUMABLE
            else "give another --out, or "
        )
        raise FileExistsError(
            f"{self.path} already holds {'a finished' if finished else 'an unfinished'} {what}: {resume}"
            "--overwrite to replace it (its files are deleted)"
        )

    def start(self, learner: str, overwrite: bool = False) -> None:
        """Claim the folder for a new run of ``learner`` (:meth:`check_new`), and with ``overwrite``
        delete every file an old run left, so one folder never mixes two runs' files."""
        self.claim()  # first: a folder another command is writing is refused as such
        self.check_new(learner, overwrite)
        self._delete(_entries(self.path))
        self.started = True

    @contextmanager
    def cleaned_on_failure(self) -> Iterator[None]:
        """Run the body; if it fails (an error, a write refused by the disk, Ctrl-C), delete what it
        left half-written (``*.tmp``), and of a new run with no checkpoint to resume from, every file
        it wrote: a failed run leaves no files that look like results."""
        try:
            yield
        except BaseException:
            entries = _entries(self.path)
            self._delete([e for e in entries if e.name.endswith(".tmp")])
            self._delete(list(self.path.glob("checkpoints/incoming")))
            resumable = any((self.path / entry).exists() for entry in RESUMABLE.values())
            if self.started and not resumable:
                self._delete([e for e in _entries(self.path) if _ours(e)])
            elif resumable:  # what --resume needs stays; a half-done export is written again
                self._delete([e for e in _entries(self.path) if _ours(e) and e.name not in RESUME_FILES])
            raise

    @staticmethod
    def _delete(entries: list[Path]) -> None:
        for entry in entries:
            shutil.rmtree(entry, ignore_errors=True) if entry.is_dir() else entry.unlink(missing_ok=True)

    def _file(self, name: str) -> Path:
        """The path of a file in the folder, made on the first write (a refused run leaves none)."""
        self.claim()
        return self.path / name

    def write_config(self, config: Any, **extra: Any) -> None:
        text = to_toml(config)
        if extra:
            text += "\n# inputs\n" + "".join(f"# {k} = {v}\n" for k, v in extra.items())
        path = self._file("config.toml")
        with naming(path):
            path.write_text(text)

    def append_metrics(self, row: dict[str, float | int], first: bool = False) -> None:
        """Append one row to metrics.csv; ``first`` starts the file anew (a new run into a folder that
        held another must not continue the old run's curve). The header comes with the first row."""
        path = self._file("metrics.csv")
        new = first or not path.exists()
        with naming(path), open(path, "w" if first else "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)

    def resume_metrics(self, key: str, last: int, saved: list[dict] | None = None) -> None:
        """Rewrite metrics.csv to what a resumed run continues from: the whole rows whose ``key``
        (step or epoch) is below ``last``, the checkpoint's, then the rows at ``last`` as the
        checkpoint ``saved`` them (the file's own where it saved none). Rows written after the
        checkpoint are written again as the run repeats that work, and a row cut by a kill is
        replaced by its saved copy: nothing glued onto half a row, no step's row lost."""
        path = self._file("metrics.csv")
        try:
            text = path.read_text()
            lines = text.splitlines()[: None if text.endswith("\n") else -1]  # a cut last row: gone
            rows = list(csv.reader(lines))
        except (OSError, UnicodeDecodeError, csv.Error):
            rows = []
        header = rows[0] if rows and key in rows[0] else list(saved[0]) if saved else None
        if header is None:
            path.unlink(missing_ok=True)  # the next row writes a new header
            return
        column = header.index(key)

        def key_of(row: list[str]) -> float:
            try:
                return float(row[column]) if len(row) == len(header) else float("nan")
            except ValueError:
                return float("nan")

        body = [(key_of(row), row) for row in rows[1:]] if rows and rows[0] == header else []
        kept = [row for k, row in body if k < last]
        at_last = (
            [[str(r.get(h, "")) for h in header] for r in saved]
            if saved
            else [r for k, r in body if k == last]
        )
        tmp = path.with_name(path.name + ".tmp")
        with naming(tmp), open(tmp, "w", newline="") as f:
            csv.writer(f).writerows([header, *kept, *at_last])
        tmp.replace(path)

    def write_json(self, name: str, data: dict) -> Path:
        path = self._file(name)
        tmp = path.with_name(path.name + ".tmp")
        with naming(tmp):
            tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False))
        tmp.replace(path)
        return path

    @property
    def correction(self) -> Path:
        return self.path / "correction.json"


def provenance(folder: Path, config: Any, may_change: tuple[str, ...]) -> dict:
    """What a checkpoint is trained on: the log's SHA-256 (the run's inputs.json) and every setting
    but those a resumed run may change."""
    from lfbl_data.config import to_dict

    inputs = folder / "inputs.json"
    log = json.loads(inputs.read_text()).get("log_sha256") if inputs.is_file() else None
    return {"log_sha256": log, "config": {k: v for k, v in to_dict(config).items() if k not in may_change}}


def foreign_checkpoint(recorded: dict | None, here: dict, checkpoint: Path) -> str | None:
    """Why a checkpoint is another run's (another log or other settings), or None where it is this
    run's; an older checkpoint, which does not record its provenance, is taken as it is."""
    if recorded is None or json_safe(recorded) == json_safe(here):
        return None
    if recorded.get("log_sha256") != here["log_sha256"]:
        what = "another log than this run's inputs.json names"
    else:
        mine, theirs = json_safe(here["config"]), json_safe(recorded["config"])
        keys = sorted(k for k in {*mine, *theirs} if mine.get(k) != theirs.get(k))
        what = f"other settings ({', '.join(keys)})"
    return (
        f"cannot resume: the checkpoint {checkpoint} was trained on {what}: it is another run's; "
        "resume the run it came from, or start a new one with --log and --out"
    )
