"""A batch of episodes as log messages, encoded topic by topic in bulk, ordered for writing.

The per-step topics are ROS 2 CDR, a whole batch's messages of a topic one numpy array
(:mod:`lfbl_data.cdr`); the Foxglove poses are JSON encoded by polars in one call (Rust, shortest
round-trip floats); the messages written once an episode (its end, its paths as Foxglove scenes, a
CarRacing track) are encoded per episode. :func:`batch_messages` returns them as one :class:`Messages`
table ordered by episode, then log time, which the writer cuts into one chunk per episode.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import orjson
import polars as pl

from lfbl_data import cdr, schema
from lfbl_data.linear import step_loss, xi_from_outputs

NS = 1_000_000_000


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
    measured: dict[str, np.ndarray] | None = None
    """recorded cars only: per field of the step's ``measured`` group that the source has, (n, T)"""
    start_ns: np.ndarray | None = None
    """log time of each episode's first step [ns] (recorded logs keep their source's clock); None:
    episodes follow each other one step apart from the file's start"""

    @property
    def n_episodes(self) -> int:
        return int(self.x.shape[0])


@dataclass
class Rows:
    """The valid (episode, step) rows of a batch, flattened in episode order, with their log times."""

    episode: np.ndarray
    step: np.ndarray
    time: np.ndarray


@dataclass
class Messages:
    """A batch's messages in write order: by episode, then log time (ties keep the order of
    :func:`batch_messages`: step, measured, reference, CarRacing, loss, pose, then the episode's own
    messages)."""

    episode: np.ndarray
    channel: np.ndarray
    time: np.ndarray
    sequence: np.ndarray
    payloads: list[bytes]

    def episodes(self) -> Iterator[slice]:
        """Each episode's messages, episode after episode."""
        bounds = [0, *(np.flatnonzero(np.diff(self.episode)) + 1).tolist(), len(self.episode)]
        return (slice(lo, hi) for lo, hi in itertools.pairwise(bounds))


def json_payloads(frame: pl.DataFrame) -> list[bytes]:
    """One JSON object per row of ``frame``."""
    # polars encodes each row in Rust, with shortest round-trip floats, and hands the payloads back as
    # bytes (under 1 µs a message; a dict dumped per step costs several, write_ndjson + splitlines 1.7×).
    return frame.select(pl.struct(pl.all()).struct.json_encode().cast(pl.Binary)).to_series().to_list()


def _struct(names: tuple[str, ...], values: np.ndarray) -> pl.Series:
    return pl.DataFrame({n: values[:, i] for i, n in enumerate(names)}).to_struct()


def _timestamp(ns: np.ndarray) -> pl.Series:
    return pl.DataFrame({"sec": ns // NS, "nsec": ns % NS}).to_struct()


def _steps(batch: EpisodeBatch, valid: np.ndarray, rows: Rows) -> list[bytes]:
    columns = {"episode": rows.episode, "step": rows.step, "t": rows.step * batch.dt}
    columns |= {group: getattr(batch, group)[valid] for group in schema.STEP_GROUPS}
    columns |= {"clipped": batch.clipped[valid], "speed_guard": batch.speed_guard[valid]}
    return cdr.encode(schema.STEP_MESSAGE, columns)


def _measured(batch: EpisodeBatch, valid: np.ndarray, rows: Rows) -> list[bytes]:
    """A recorded car's signals, NaN for those the source does not have."""
    unmeasured = np.full(valid.shape, np.nan)
    names = schema.MEASURED_GROUPS["measured"]
    columns = {name: batch.measured.get(name, unmeasured)[valid] for name in names}
    return cdr.encode(schema.MEASURED_MESSAGE, {"episode": rows.episode, "step": rows.step, **columns})


def _references(batch: EpisodeBatch, valid: np.ndarray, rows: Rows) -> list[bytes]:
    columns = {"episode": rows.episode, "step": rows.step, "xi_ref": batch.xi_ref[valid]}
    return cdr.encode(schema.REFERENCE_MESSAGE, columns | {"v_ref": batch.v_ref[valid]})


def _carracing(batch: EpisodeBatch, valid: np.ndarray, rows: Rows) -> list[bytes]:
    c = batch.carracing
    recovering = c["recovering"][valid] if "recovering" in c else np.zeros(len(rows.step), bool)
    columns = {"episode": rows.episode, "step": rows.step, "reward": c["reward"][valid]}
    columns |= {group: c[group][valid] for group in schema.CARRACING_GROUPS}
    columns |= {"tiles": c["tiles"][valid], "recovering": recovering}
    return cdr.encode(schema.CARRACING_MESSAGE, columns)


def _losses(batch: EpisodeBatch, valid: np.ndarray, rows: Rows) -> list[bytes]:
    """Each step's discrete LFBL loss, ξ_{k+1} from the next step or, after the last, the final state."""
    xi_now = xi_from_outputs(batch.y, batch.ydot)
    xi_next = np.roll(xi_now, -1, axis=1)
    last = np.asarray(batch.length) - 1
    episodes = np.arange(batch.n_episodes)
    xi_next[episodes, last] = xi_from_outputs(batch.final_y, batch.final_ydot)
    loss = step_loss(batch.v[valid], xi_now[valid], xi_next[valid], batch.dt)
    return cdr.encode(schema.LOSS_MESSAGE, {"episode": rows.episode, "step": rows.step, "loss": loss})


def _placement(x: np.ndarray) -> tuple[pl.Series, pl.Series]:
    """The car's position (z = 0) and its yaw as a quaternion, of states ``x`` (k, 5)."""
    half_yaw = 0.5 * x[:, 2]
    zeros = np.zeros(len(x))
    position = _struct(("x", "y", "z"), np.c_[x[:, :2], zeros])
    return position, _struct(("x", "y", "z", "w"), np.c_[zeros, zeros, np.sin(half_yaw), np.cos(half_yaw)])


def _poses(x: np.ndarray, times: np.ndarray) -> list[bytes]:
    """Foxglove PoseInFrame messages of states ``x`` (k, 5) at ``times``: the car's position and yaw."""
    position, orientation = _placement(x)
    pose = pl.DataFrame({"position": position, "orientation": orientation}).to_struct("pose")
    return json_payloads(pl.DataFrame({"timestamp": _timestamp(times), "frame_id": "world", "pose": pose}))


def _transforms(x: np.ndarray, times: np.ndarray) -> list[bytes]:
    """Foxglove FrameTransform messages world → car at ``times``, so a 3D panel can follow the car."""
    translation, rotation = _placement(x)
    columns = {
        "timestamp": _timestamp(times),
        "parent_frame_id": "world",
        "child_frame_id": "car",
        "translation": translation,
        "rotation": rotation,
    }
    return json_payloads(pl.DataFrame(columns))


def step_topics(
    batch: EpisodeBatch, valid: np.ndarray, rows: Rows, pose_every: int
) -> list[tuple[str, np.ndarray, list[bytes]]]:
    """The batch's per-step messages: (topic, the rows they belong to, payloads)."""
    every = np.arange(len(rows.step))
    topics = [(schema.STEP_TOPIC, every, _steps(batch, valid, rows))]
    if batch.measured:
        topics.append((schema.MEASURED_TOPIC, every, _measured(batch, valid, rows)))
    if batch.xi_ref is not None:
        topics.append((schema.REFERENCE_TOPIC, every, _references(batch, valid, rows)))
    if batch.carracing is not None:
        topics.append((schema.CARRACING_TOPIC, every, _carracing(batch, valid, rows)))
    topics.append((schema.LOSS_TOPIC, every, _losses(batch, valid, rows)))
    posed = np.flatnonzero(rows.step % pose_every == 0)
    topics.append((schema.POSE_TOPIC, posed, _poses(batch.x[valid][posed], rows.time[posed])))
    topics.append((schema.TF_TOPIC, posed, _transforms(batch.x[valid][posed], rows.time[posed])))
    return topics


def _episode_ends(batch: EpisodeBatch, numbers: np.ndarray) -> list[bytes]:
    """The ``/lfbl/episode`` messages: how each episode ended and its state after the last step."""
    final = pl.DataFrame(
        {g: _struct(f, getattr(batch, f"final_{g}")) for g, f in schema.FINAL_GROUPS.items()}
    ).to_struct("final")
    columns = {
        "episode": numbers,
        "seed": np.asarray(batch.seed, dtype=np.int64),
        "steps": np.asarray(batch.length, dtype=np.int64),
        "terminated": np.asarray(batch.terminated, dtype=bool),
        "truncated": np.asarray(batch.truncated, dtype=bool),
        "final": final,
    }
    if batch.goal is not None:
        columns["goal"] = _struct(schema.XI_FIELDS, batch.goal)
    return json_payloads(pl.DataFrame(columns))


def _tracks(batch: EpisodeBatch, numbers: np.ndarray, starts: np.ndarray) -> list[tuple[str, list[bytes]]]:
    """CarRacing's ``/lfbl/track`` messages and their scenes, one each an episode."""
    tracks, scenes = [], []
    for (centerline, half_width), episode, start in zip(
        batch.tracks, numbers.tolist(), starts.tolist(), strict=True
    ):
        track = {
            "episode": episode,
            "half_width": float(half_width),
            "tiles": len(centerline),
            "centerline": [{"x": px, "y": py} for px, py in np.asarray(centerline).tolist()],
        }
        tracks.append(orjson.dumps(track))
        scenes.append(orjson.dumps(_road(start, np.asarray(centerline, dtype=float), float(half_width))))
    return [(schema.TRACK_TOPIC, tracks), (schema.TRACK_SCENE_TOPIC, scenes)]


def _paths(batch: EpisodeBatch, ends: np.ndarray) -> list[tuple[str, list[bytes]]]:
    """The driven path (and the plan followed) of each episode as Foxglove scenes."""
    driven, planned = [], []
    for e, end in enumerate(ends.tolist()):
        path = np.vstack([batch.x[e, : batch.length[e], :2], batch.final_x[e, :2]])
        driven.append(orjson.dumps(_scene(end, "driven", [_line(path, DRIVEN)])))
        if batch.xi_ref is not None:
            plan = np.vstack([batch.xi_ref[e, : batch.length[e]][:, [0, 2]], batch.goal[e, [0, 2]]])
            planned.append(orjson.dumps(_scene(end, "plan", [_line(plan, PLANNED)])))
    return [(schema.PATH_TOPIC, driven)] + ([(schema.PLAN_TOPIC, planned)] if planned else [])


def batch_messages(
    batch: EpisodeBatch,
    rows: Rows,
    valid: np.ndarray,
    numbers: np.ndarray,
    starts: np.ndarray,
    pose_every: int,
) -> Messages:
    """Every message of the batch: its per-step topics, then per episode (at its first step) its track
    and (after its last step) its end and paths, in write order. ``numbers``: the episodes' numbers in
    the log; ``starts``: their first steps' log times [ns]."""
    ends = starts + batch.length * round(batch.dt * NS)
    episodes, times, sequences, channels, payloads = [], [], [], [], []

    def add(topic: str, episode: np.ndarray, time: np.ndarray, sequence: np.ndarray, encoded: list[bytes]):
        episodes.append(episode)
        times.append(time)
        sequences.append(sequence)
        channels.append(np.full(len(encoded), schema.CHANNEL_IDS[topic]))
        payloads.extend(encoded)

    for topic, indices, encoded in step_topics(batch, valid, rows, pose_every):
        add(topic, rows.episode[indices], rows.time[indices], rows.step[indices], encoded)
    once = _tracks(batch, numbers, starts) if batch.tracks is not None else []
    once.append((schema.START_TOPIC, _start_markers(batch, numbers, starts)))
    once += [(schema.EPISODE_TOPIC, _episode_ends(batch, numbers)), *_paths(batch, ends)]
    zeros = np.zeros(len(numbers), dtype=np.int64)
    for topic, encoded in once:
        at = starts if topic in (schema.TRACK_TOPIC, schema.TRACK_SCENE_TOPIC, schema.START_TOPIC) else ends
        add(topic, numbers, at, zeros, encoded)
    episode, time = np.concatenate(episodes), np.concatenate(times)
    order = np.lexsort((time, episode))  # stable: ties keep the order added
    return Messages(
        episode=episode[order],
        channel=np.concatenate(channels)[order],
        time=time[order],
        sequence=np.concatenate(sequences)[order],
        payloads=[payloads[i] for i in order.tolist()],
    )


DRIVEN = {"r": 0.1, "g": 0.4, "b": 0.9, "a": 1.0}
PLANNED = {"r": 0.9, "g": 0.5, "b": 0.1, "a": 1.0}
TRACK = {"r": 0.5, "g": 0.5, "b": 0.5, "a": 1.0}


_IDENTITY = {
    "position": {"x": 0.0, "y": 0.0, "z": 0.0},
    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
}
ROAD = {"r": 0.5, "g": 0.5, "b": 0.5, "a": 0.35}
START = {"r": 0.1, "g": 0.7, "b": 0.2, "a": 1.0}


def _line(points: np.ndarray, color: dict, thickness: float = 0.05) -> dict:
    """A Foxglove line strip (type 0) through ``points`` (k, 2), its thickness in world units."""
    finite = points[np.isfinite(points).all(axis=1)]
    return {
        "type": 0,
        "pose": _IDENTITY,
        "thickness": thickness,
        "scale_invariant": False,
        "points": [{"x": px, "y": py, "z": 0.0} for px, py in finite.tolist()],
        "color": color,
        "colors": [],
        "indices": [],
    }


def _scene(
    t_ns: int, entity: str, lines: list[dict], texts: list[dict] = (), spheres: list[dict] = ()
) -> dict:
    """A Foxglove SceneUpdate of one entity. Every episode's entity of a kind has the same id
    (``driven``, ``plan``, ``track``, ``start``), so each replaces the last one in a 3D panel."""
    stamp = {"sec": t_ns // NS, "nsec": t_ns % NS}
    entity = {
        "timestamp": stamp,
        "frame_id": "world",
        "id": entity,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": list(spheres),
        "cylinders": [],
        "lines": lines,
        "triangles": [],
        "texts": list(texts),
        "models": [],
    }
    return {"deletions": [], "entities": [entity]}


def _road(t_ns: int, centerline: np.ndarray, half_width: float) -> dict:
    """A CarRacing track: the road surface at its true width, both edges and the centreline."""
    loop = np.vstack([centerline, centerline[:1]])
    tangent = np.roll(loop, -1, axis=0) - np.roll(loop, 1, axis=0)
    tangent[[0, -1]] = loop[1] - loop[-2]  # the loop's seam: one tangent for both ends
    normal = np.c_[-tangent[:, 1], tangent[:, 0]] / np.maximum(np.hypot(*tangent.T), 1e-12)[:, None]
    lines = [
        _line(loop, ROAD, thickness=2 * half_width),
        _line(loop + half_width * normal, TRACK, thickness=0.3),
        _line(loop - half_width * normal, TRACK, thickness=0.3),
        _line(loop, TRACK),
    ]
    return _scene(t_ns, "track", lines)


def _start_markers(batch: EpisodeBatch, numbers: np.ndarray, starts: np.ndarray) -> list[bytes]:
    """Where each episode starts: a sphere at its first position and its number beside it."""
    markers = []
    for e, (episode, start) in enumerate(zip(numbers.tolist(), starts.tolist(), strict=True)):
        px, py = (float(v) for v in batch.x[e, 0, :2])
        pose = {"position": {"x": px, "y": py, "z": 0.0}, "orientation": _IDENTITY["orientation"]}
        sphere = {"pose": pose, "size": {"x": 0.5, "y": 0.5, "z": 0.5}, "color": START}
        text = {
            "pose": pose,
            "billboard": True,
            "font_size": 14.0,
            "scale_invariant": True,
            "color": START,
            "text": f"episode {episode} (seed {int(batch.seed[e])})",
        }
        markers.append(orjson.dumps(_scene(start, "start", [], [text], [sphere])))
    return markers
