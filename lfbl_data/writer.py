"""MCAP writer for lfbl logs: crash-safe, episode by episode.

Rules: one zstd chunk per episode (the chunk is closed at every episode's end and never in between,
so a SIGKILL, a cut or a bad CRC loses at most one episode), every metadata record carries a CRC of
its own (MCAP does not checksum metadata), and the file is written under an exclusively created
``NAME.part`` and moved to ``NAME`` only when it is complete (:mod:`lfbl_data.files`).
"""

from __future__ import annotations

import functools
import platform
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np
import orjson
import polars as pl

from lfbl_data import schema
from lfbl_data.errors import LfblError
from lfbl_data.files import check_output, exclusive_part, publish
from lfbl_data.mcap_file import ChunkWriter
from lfbl_data.scan import metadata_crc

NS = 1_000_000_000
RAW_CHUNK = 20_000
"""Raw source messages per chunk."""


@dataclass
class EpisodeBatch:
    """Episodes of one plant, padded to a common length ``T``; arrays are indexed [episode, step, ...].

    Steps at or past ``length[e]`` are padding and are never written. ``final_*`` hold the state after
    each episode's last step.
    """

    x: np.ndarray
    u: np.ndarray
    u_cmd: np.ndarray
    v: np.ndarray
    y: np.ndarray
    ydot: np.ndarray
    clipped: np.ndarray
    speed_guard: np.ndarray
    length: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    seed: np.ndarray
    final_x: np.ndarray
    final_y: np.ndarray
    final_ydot: np.ndarray
    dt: float
    xi_ref: np.ndarray | None = None
    """the planner's ξ_ref,k at each step (n, T, 4), when a plan is followed"""
    v_ref: np.ndarray | None = None
    """the planner's v_ref,k (n, T, 2)"""
    goal: np.ndarray | None = None
    """ξ_ref,N, where each plan ends (n, 4)"""
    carracing: dict[str, np.ndarray] | None = None
    """CarRacing only: ``command`` (n, T, 3), ``extra`` (n, T, 7), ``reward`` (n, T), ``tiles`` (n, T),
    ``recovering`` (n, T; optional)"""
    tracks: list[tuple[np.ndarray, float]] | None = None
    """CarRacing only: per episode its track's centreline (k, 2) and half width"""
    start_ns: np.ndarray | None = None
    """log time of each episode's first step [ns] (recorded logs keep their source's clock); None:
    episodes follow each other one step apart from the file's start"""

    @property
    def n_episodes(self) -> int:
        return int(self.x.shape[0])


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


def _struct(names: tuple[str, ...], values: np.ndarray) -> pl.Series:
    return pl.DataFrame({n: values[:, i] for i, n in enumerate(names)}).to_struct()


def _ndjson_lines(frame: pl.DataFrame) -> list[bytes]:
    # polars writes nested structs as JSON objects in Rust, with shortest round-trip floats:
    # about 1 µs a message, where building and dumping a dict per step costs several.
    return frame.write_ndjson().encode().splitlines()


def _timestamp(ns: np.ndarray) -> pl.Series:
    return pl.DataFrame({"sec": ns // NS, "nsec": ns % NS}).to_struct()


@dataclass
class Rows:
    """The valid (episode, step) rows of a batch, flattened in episode order, with their log times."""

    episode: np.ndarray
    step: np.ndarray
    time: np.ndarray


def _steps(batch: EpisodeBatch, valid: np.ndarray, rows: Rows) -> list[bytes]:
    columns = {"episode": rows.episode, "step": rows.step, "t": rows.step * batch.dt}
    for group, fields in schema.STEP_GROUPS.items():
        columns[group] = _struct(fields, getattr(batch, group)[valid])
    columns["clipped"] = batch.clipped[valid]
    columns["speed_guard"] = batch.speed_guard[valid]
    return _ndjson_lines(pl.DataFrame(columns))


def _references(batch: EpisodeBatch, valid: np.ndarray, rows: Rows) -> list[bytes]:
    return _ndjson_lines(
        pl.DataFrame(
            {
                "episode": rows.episode,
                "step": rows.step,
                "xi_ref": _struct(schema.XI_FIELDS, batch.xi_ref[valid]),
                "v_ref": _struct(schema.VIRTUAL_FIELDS, batch.v_ref[valid]),
            }
        )
    )


def _carracing(batch: EpisodeBatch, valid: np.ndarray, rows: Rows) -> list[bytes]:
    c = batch.carracing
    return _ndjson_lines(
        pl.DataFrame(
            {
                "episode": rows.episode,
                "step": rows.step,
                **{g: _struct(f, c[g][valid]) for g, f in schema.CARRACING_GROUPS.items()},
                "reward": c["reward"][valid],
                "tiles": c["tiles"][valid].astype(np.int64),
                "recovering": c["recovering"][valid] if "recovering" in c else np.zeros(len(rows.step), bool),
            }
        )
    )


def _poses(x: np.ndarray, times: np.ndarray) -> list[bytes]:
    """Foxglove PoseInFrame messages of states ``x`` (k, 5) at ``times``: the car's position and yaw."""
    half_yaw = 0.5 * x[:, 2]
    zeros = np.zeros(len(x))
    pose = pl.DataFrame(
        {
            "position": _struct(("x", "y", "z"), np.c_[x[:, :2], zeros]),
            "orientation": _struct(
                ("x", "y", "z", "w"), np.c_[zeros, zeros, np.sin(half_yaw), np.cos(half_yaw)]
            ),
        }
    ).to_struct("pose")
    return _ndjson_lines(pl.DataFrame({"timestamp": _timestamp(times), "frame_id": "world", "pose": pose}))


def step_topics(
    batch: EpisodeBatch, valid: np.ndarray, rows: Rows, pose_every: int
) -> list[tuple[str, np.ndarray, list[bytes]]]:
    """The batch's per-step messages, encoded in bulk: (topic, the rows they belong to, payloads)."""
    every = np.arange(len(rows.step))
    topics = [(schema.STEP_TOPIC, every, _steps(batch, valid, rows))]
    if batch.xi_ref is not None:
        topics.append((schema.REFERENCE_TOPIC, every, _references(batch, valid, rows)))
    if batch.carracing is not None:
        topics.append((schema.CARRACING_TOPIC, every, _carracing(batch, valid, rows)))
    posed = np.flatnonzero(rows.step % pose_every == 0)
    topics.append((schema.POSE_TOPIC, posed, _poses(batch.x[valid][posed], rows.time[posed])))
    return topics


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
        self._file = open(self.part_path, "wb")
        self._mcap = ChunkWriter(self._file, profile="lfbl", library=f"lfbl {package_versions()['lfbl']}")
        self._channels = {}
        schema_ids: dict[str, int] = {}  # the three scene topics share one SceneUpdate schema
        for topic, topic_schema in schema.TOPIC_SCHEMAS.items():
            title = topic_schema["title"]
            if title not in schema_ids:
                schema_ids[title] = self._mcap.register_schema(
                    title, "jsonschema", schema.schema_bytes(topic_schema)
                )
            self._channels[topic] = self._mcap.register_channel(topic, "json", schema_ids[title])
            assert self._channels[topic] == schema.CHANNEL_IDS[topic], "mcap numbered channels differently"
        file_info = {
            "version": schema.FORMAT_VERSION,
            "first_episode": str(first_episode),
            **package_versions(),
        }
        self._add_metadata("lfbl.format", file_info)
        for name, record in (metadata or {}).items():
            self._add_metadata(name, record)
        self._file.flush()
        self.pose_every = pose_every
        self.first_episode = first_episode
        self.episodes_written = 0
        self.steps_written = 0
        self.clipped_steps = 0
        self._clock_ns = 0
        self._closed = False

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
        topics = [
            (self._channels[topic], indices, lines)
            for topic, indices, lines in step_topics(batch, valid, rows, self.pose_every)
        ]
        bounds = np.concatenate(([0], np.cumsum(batch.length)))
        for e in range(n):
            lo, hi = int(bounds[e]), int(bounds[e + 1])
            ends = self._episode_topics(
                batch, e, int(numbers[e]), int(starts[e]), int(starts[e] + batch.length[e] * dt_ns)
            )
            self._write_chunk(lo, hi, rows, topics, ends)
            self.episodes_written += 1
            self.steps_written += hi - lo
            if on_episode is not None:
                on_episode()
        self._clock_ns = int(starts[-1] + (batch.length[-1] + 1) * dt_ns)

    def _write_chunk(
        self,
        lo: int,
        hi: int,
        rows: Rows,
        topics: list[tuple[int, np.ndarray, list[bytes]]],
        ends: list[tuple[str, int, bytes]],
    ) -> None:
        """One episode's chunk: its rows lo … hi−1 of every per-step topic and its episode messages,
        in log-time order (per step: step, reference, CarRacing, pose), flushed to disk."""
        channels, times, sequences, payloads = [], [], [], []
        for channel, indices, lines in topics:
            a, b = np.searchsorted(indices, [lo, hi])
            channels.append(np.full(b - a, channel))
            times.append(rows.time[indices[a:b]])
            sequences.append(rows.step[indices[a:b]])
            payloads += lines[a:b]
        channels.append(np.array([self._channels[topic] for topic, _, _ in ends], dtype=np.int64))
        times.append(np.array([t for _, t, _ in ends], dtype=np.int64))
        sequences.append(np.zeros(len(ends), dtype=np.int64))
        payloads += [payload for _, _, payload in ends]
        time = np.concatenate(times)
        order = np.argsort(time, kind="stable")
        self._mcap.add_chunk(
            np.concatenate(channels)[order],
            time[order],
            [payloads[i] for i in order],
            np.concatenate(sequences)[order],
        )
        self._file.flush()

    def _episode_topics(self, batch: EpisodeBatch, e: int, episode: int, start_ns: int, end_ns: int):
        """(topic, log time, payload) of the messages written once an episode: its track (CarRacing),
        its end, and the driven and planned paths as Foxglove scenes."""
        messages = []
        if batch.tracks is not None:
            centerline, half_width = batch.tracks[e]
            track = {
                "episode": episode,
                "half_width": float(half_width),
                "tiles": len(centerline),
                "centerline": [{"x": px, "y": py} for px, py in np.asarray(centerline).tolist()],
            }
            loop = np.vstack([centerline, centerline[:1]])
            messages += [
                (schema.TRACK_TOPIC, start_ns, track),
                (schema.TRACK_SCENE_TOPIC, start_ns, _line_strip(start_ns, f"track-{episode}", loop, TRACK)),
            ]
        driven = np.vstack([batch.x[e, : batch.length[e], :2], batch.final_x[e, :2]])
        messages += [
            (schema.EPISODE_TOPIC, end_ns, self._episode_message(batch, e, episode)),
            (schema.PATH_TOPIC, end_ns, _line_strip(end_ns, f"driven-{episode}", driven, DRIVEN)),
        ]
        if batch.xi_ref is not None:
            planned = np.vstack([batch.xi_ref[e, : batch.length[e]][:, [0, 2]], batch.goal[e, [0, 2]]])
            messages.append(
                (schema.PLAN_TOPIC, end_ns, _line_strip(end_ns, f"plan-{episode}", planned, PLANNED))
            )
        return [(topic, t, orjson.dumps(message)) for topic, t, message in messages]

    def _episode_message(self, batch: EpisodeBatch, e: int, episode: int) -> dict:
        final = {
            group: dict(zip(fields, getattr(batch, f"final_{group}")[e].tolist(), strict=True))
            for group, fields in schema.FINAL_GROUPS.items()
        }
        message = {
            "episode": episode,
            "seed": int(batch.seed[e]),
            "steps": int(batch.length[e]),
            "terminated": bool(batch.terminated[e]),
            "truncated": bool(batch.truncated[e]),
            "final": final,
        }
        if batch.goal is not None:
            message["goal"] = dict(zip(schema.XI_FIELDS, batch.goal[e].tolist(), strict=True))
        return message

    def write_raw(self, name: str, time_ns: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        """A recorded source's values as they were read, on ``/lfbl/raw/NAME`` (``NAME``: a bag's topic
        or ``csv``): one message per sample, each field nested by its dotted path, so Foxglove plots
        ``/lfbl/raw/odom.twist.twist.linear.x`` by the bag's own path; a quaternion (four columns) is an
        {x, y, z, w} object. Written in chunks of ``RAW_CHUNK`` messages."""
        topic = schema.raw_topic(name)
        shapes = {path: (np.ndim(c) == 2) for path, c in columns.items()}
        schema_id = self._mcap.register_schema(
            schema.RAW_TITLE, "jsonschema", schema.schema_bytes(schema.raw_schema(name, shapes))
        )
        channel = self._mcap.register_channel(topic, "json", schema_id)
        values = {path: np.asarray(c, dtype=float).tolist() for path, c in columns.items()}
        payloads = []
        for i in range(len(time_ns)):
            message: dict = {}
            for path, column in values.items():
                value = column[i]
                if shapes[path]:
                    value = dict(zip("xyzw", value, strict=True))
                elif value != value:  # NaN: an empty CSV cell, left out of the message
                    continue
                node = message
                *parents, leaf = path.split(".")
                for part in parents:
                    node = node.setdefault(part, {})
                node[leaf] = value
            payloads.append(orjson.dumps(message))
        time_ns = np.asarray(time_ns, dtype=np.int64)
        for lo in range(0, len(payloads), RAW_CHUNK):
            hi = min(lo + RAW_CHUNK, len(payloads))
            self._mcap.add_chunk(
                np.full(hi - lo, channel), time_ns[lo:hi], payloads[lo:hi], np.arange(lo, hi)
            )
        self._file.flush()

    def _add_metadata(self, name: str, record: dict[str, str]) -> None:
        self._mcap.add_metadata(name, {**record, "crc32": metadata_crc(name, record)})

    def close(self, complete: bool = True) -> Path:
        """Finish the file. A complete file is renamed to its final name; an incomplete one keeps
        ``.part`` (it is still a valid, indexed MCAP file holding every episode written)."""
        if self._closed:
            return self.path if complete else self.part_path
        self._closed = True
        self._add_metadata(
            "lfbl.end",
            {
                "complete": str(complete).lower(),
                "episodes": str(self.episodes_written),
                "steps": str(self.steps_written),
            },
        )
        self._mcap.finish()
        self._file.close()
        if complete:
            publish(self.part_path, self.path, self.overwrite)
            return self.path
        return self.part_path


DRIVEN = {"r": 0.1, "g": 0.4, "b": 0.9, "a": 1.0}
PLANNED = {"r": 0.9, "g": 0.5, "b": 0.1, "a": 1.0}
TRACK = {"r": 0.5, "g": 0.5, "b": 0.5, "a": 1.0}


def _line_strip(t_ns: int, entity: str, points: np.ndarray, color: dict) -> dict:
    """A Foxglove SceneUpdate holding one line strip (type 0) through ``points`` (k, 2)."""
    stamp = {"sec": t_ns // NS, "nsec": t_ns % NS}
    finite = points[np.isfinite(points).all(axis=1)]
    return {
        "deletions": [],
        "entities": [
            {
                "timestamp": stamp,
                "frame_id": "world",
                "id": entity,
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": False,
                "metadata": [],
                "arrows": [],
                "cubes": [],
                "spheres": [],
                "cylinders": [],
                "lines": [
                    {
                        "type": 0,
                        "pose": {
                            "position": {"x": 0.0, "y": 0.0, "z": 0.0},
                            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                        },
                        "thickness": 0.05,
                        "scale_invariant": False,
                        "points": [{"x": px, "y": py, "z": 0.0} for px, py in finite.tolist()],
                        "color": color,
                        "colors": [],
                        "indices": [],
                    }
                ],
                "triangles": [],
                "texts": [],
                "models": [],
            }
        ],
    }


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
