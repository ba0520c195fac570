"""MCAP writer for lfbl logs: crash-safe, episode by episode.

Rules: one zstd chunk per episode (the chunk is closed at every episode's end and never in between,
so a SIGKILL, a cut or a bad CRC loses at most one episode), every metadata record carries a CRC of
its own (MCAP does not checksum metadata) and is written twice, at the start and at the end (a
damaged ``lfbl.format`` or ``lfbl.run`` record costs nothing), a topic's channel is declared where
it is first written, and the file is written under an exclusively created ``NAME.part`` and moved to
``NAME`` only when it is complete (:mod:`lfbl_data.files`).
"""

from __future__ import annotations

import contextlib
import functools
import platform
from collections.abc import Callable, Iterator
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np

from lfbl_data import schema
from lfbl_data.encode import NS, EpisodeBatch, Rows, batch_messages
from lfbl_data.errors import LfblError, os_advice
from lfbl_data.files import check_output, exclusive_part, publish
from lfbl_data.mcap_file import ChunkWriter
from lfbl_data.raw import RawLayout
from lfbl_data.scan import metadata_crc

RAW_CHUNK = 20_000
"""Raw source messages per chunk."""


@functools.cache
def package_versions() -> dict[str, str]:
    names = ("lfbl", "numpy", "mcap", "polars", "gymnasium", "torch", "d3rlpy")
    versions = {"python": platform.python_version()}
    for name in names:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


class LogWriter:
    """Write lfbl episodes to an MCAP file.

    Args:
        path: the final file name; the file is written as ``path + ".part"`` until :meth:`close`.
        metadata: MCAP metadata records to write first, name → {key: value} (config, seed, parameters).
        pose_every: write a Foxglove pose every this many steps (10 at Δt = 0.02 is 5 Hz).
        first_episode: the number of the file's first episode (a collection fanned out over several
            files numbers its episodes across them, so a folder of them reads as one run).
        overwrite: replace an existing ``path`` when the log is complete (refused otherwise).

    Raises:
        FileExistsError: ``path`` exists (without ``overwrite``), or ``path.part`` does: another
            writer is at work on it, or a crash left it.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]] | None = None,
        pose_every: int = 10,
        first_episode: int = 0,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        self.overwrite = overwrite
        check_output(self.path, overwrite)
        self.part_path = exclusive_part(self.path)
        self._failed = False
        self._file = open(self.part_path, "wb")
        with self._writes():
            self._start(metadata, first_episode)
        self.pose_every = pose_every
        self.first_episode = first_episode
        self.episodes_written = 0
        self.steps_written = 0
        self.clipped_steps = 0
        self._clock_ns = 0
        self._closed = False

    def _start(self, metadata: dict[str, dict[str, str]] | None, first_episode: int) -> None:
        """The header and metadata records, flushed (a readable file from the start)."""
        self._mcap = ChunkWriter(self._file, profile="lfbl", library=f"lfbl {package_versions()['lfbl']}")
        self._schema_ids: dict[str, int] = {}  # the three scene topics share one SceneUpdate schema
        file_info = {
            "version": schema.FORMAT_VERSION,
            "first_episode": str(first_episode),
            **package_versions(),
        }
        self._records = {"lfbl.format": file_info, **(metadata or {})}
        for name, record in self._records.items():
            self._add_metadata(name, record)
        self._mcap.flush()

    @contextlib.contextmanager
    def _writes(self) -> Iterator[None]:
        """Report a failed write (a full disk, a read-only or lost mount) as one error naming the file."""
        try:
            yield
        except OSError as err:
            self._failed = True
            failure = LogWriteError(
                f"could not write {self.part_path} ({err.strerror or err}): {os_advice(err)}; the episodes "
                "written before the failure stay readable in that file ('lfbl-collect recover' rewrites it "
                "as a complete log)"
            )
            failure.reason = f"{err.strerror or err}: {os_advice(err)}"
            raise failure from None

    def _register(self, channel_ids: np.ndarray) -> None:
        """Declare the channels of these ids not yet declared (their schema and channel records go into
        the next chunk): a log declares only the topics it writes, each under its fixed id."""
        for channel_id in np.unique(channel_ids).tolist():
            if channel_id in self._mcap.channels:
                continue
            topic = schema.TOPIC_OF_CHANNEL[channel_id]
            spec = schema.TOPICS[topic]
            if spec.name not in self._schema_ids:
                self._schema_ids[spec.name] = self._mcap.register_schema(spec.name, spec.encoding, spec.data)
            self._mcap.register_channel(topic, spec.message_encoding, self._schema_ids[spec.name], channel_id)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(complete=exc_type is None)

    def write(self, batch: EpisodeBatch, on_episode: Callable[[], object] | None = None) -> None:
        """Append every episode of ``batch``, each as one chunk flushed to disk (then ``on_episode``)."""
        n, horizon = batch.x.shape[:2]
        valid = np.arange(horizon)[None, :] < batch.length[:, None]
        for name in ("x", "u", "u_cmd", "v", "y", "ydot"):
            check_finite(name, getattr(batch, name), valid, self.first_episode + self.episodes_written)
        self.clipped_steps += int(batch.clipped[valid].sum())
        dt_ns = round(batch.dt * NS)
        if batch.start_ns is not None:
            starts = np.asarray(batch.start_ns, dtype=np.int64)
        else:
            starts = self._clock_ns + np.concatenate(([0], np.cumsum(batch.length[:-1] + 1))) * dt_ns
        numbers = self.first_episode + self.episodes_written + np.arange(n)
        rows = Rows(
            episode=np.broadcast_to(numbers[:, None], (n, horizon))[valid],
            step=np.broadcast_to(np.arange(horizon), (n, horizon))[valid],
            time=(starts[:, None] + np.arange(horizon)[None, :] * dt_ns)[valid],
        )
        messages = batch_messages(batch, rows, valid, numbers, starts, self.pose_every)
        for chunk in messages.episodes():
            self._register(messages.channel[chunk])
            with self._writes():
                self._mcap.add_chunk(
                    messages.channel[chunk],
                    messages.time[chunk],
                    messages.payloads[chunk],
                    messages.sequence[chunk],
                )
            self.episodes_written += 1
            if on_episode is not None:
                on_episode()
        self.steps_written += len(rows.step)
        self._clock_ns = int(starts[-1] + (batch.length[-1] + 1) * dt_ns)

    def write_raw(self, name: str, time_ns: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        """A recorded source's values as they were read, on ``/lfbl/raw/NAME`` (``NAME``: a bag's topic
        or ``csv``): one CDR message per sample (:mod:`lfbl_data.raw`), each field nested by its dotted
        path, so Foxglove plots ``/lfbl/raw/odom.twist.twist.linear.x`` by the bag's own path; a
        quaternion (four columns) is an {x, y, z, w} group; an empty CSV cell is NaN. Written in chunks
        of ``RAW_CHUNK`` messages."""
        layout = RawLayout.of(name, columns)
        schema_id = self._mcap.register_schema(layout.schema_name, "ros2msg", layout.ros2msg.encode())
        channel_id = max([schema.RAW_CHANNELS - 1, *self._mcap.channels]) + 1
        channel = self._mcap.register_channel(
            schema.raw_topic(name), "cdr", schema_id, channel_id, metadata=layout.metadata
        )
        payloads = layout.encode(columns)
        time_ns = np.asarray(time_ns, dtype=np.int64)
        for lo in range(0, len(payloads), RAW_CHUNK):
            hi = min(lo + RAW_CHUNK, len(payloads))
            with self._writes():
                self._mcap.add_chunk(
                    np.full(hi - lo, channel), time_ns[lo:hi], payloads[lo:hi], np.arange(lo, hi)
                )

    def _add_metadata(self, name: str, record: dict[str, str]) -> None:
        self._mcap.add_metadata(name, {**record, "crc32": metadata_crc(name, record)})

    def close(self, complete: bool = True) -> Path:
        """Finish the file. A complete file is renamed to its final name; an incomplete one keeps
        ``.part`` (it is still a valid, indexed MCAP file holding every episode written), unless it
        holds no episode: then it is deleted, as it has nothing to rescue."""
        if self._closed:
            return self.path if complete else self.part_path
        self._closed = True
        if self._failed:  # nothing more is written after a failed write; the .part keeps what was
            with contextlib.suppress(OSError):
                self._mcap.finish()
            with contextlib.suppress(OSError):  # its unwritten buffer fails again: close it anyway
                self._file.close()
            return self.part_path
        end = {
            "complete": str(complete).lower(),
            "episodes": str(self.episodes_written),
            "steps": str(self.steps_written),
        }
        with self._writes():
            for name, record in self._records.items():  # a second copy: one damaged record costs nothing
                self._add_metadata(name, record)
            self._add_metadata("lfbl.end", end)
            self._mcap.finish()
            self._file.close()
        if complete:
            publish(self.part_path, self.path, self.overwrite)
            return self.path
        if self.episodes_written == 0:  # failed before its first episode: nothing to rescue
            self.part_path.unlink(missing_ok=True)
        return self.part_path


class LogWriteError(LfblError, OSError):
    """The log file could not be written (a full disk, a read-only or lost mount)."""

    reason = ""
    """the machine's error and what to do, without the part file's rescue"""


class NonFiniteValue(LfblError, ValueError):
    """A rollout produced NaN or inf (from its settings or its correction); nothing of it is logged."""


def check_finite(name: str, values: np.ndarray, valid: np.ndarray, first_episode: int) -> None:
    """Refuse to log NaN or inf: a silent NaN in a log poisons every stage after it. ``values`` is
    (episodes, steps, fields), ``valid`` marks the steps that are logged."""
    bad = ~np.isfinite(values).all(axis=-1) & valid
    if bad.any():
        episode, step = (int(i) for i in np.argwhere(bad)[0])
        raise NonFiniteValue(
            f"{name} became NaN or inf at episode {first_episode + episode}, step {step}: the plant, "
            "controller or correction settings drive the car to non-finite values; the episodes "
            "before it are kept in the .part file"
        )
