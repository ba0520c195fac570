"""Read the raw signals a mapping names from a CSV file (``csv_source``), a ROS 2 bag or an imported log.

Each signal comes back as its own time series in SI units (samples where it is empty are left out, so
topics at different rates and CSV columns with gaps both work), with the untouched values alongside
for the imported log's raw topics. Bags are read with ``rosbags`` (pure Python, no ROS install; MCAP
and sqlite3 bags; ``ackermann_msgs`` is registered here since rosbags' type store lacks it, and types
a bag embeds are taken from the bag).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from collectors.recorded.csv_source import read_csv
from collectors.recorded.mapping import GEODETIC, ImportMap, ImportMapError, mapped
from collectors.recorded.series import RawTopic, Recording, Series, SourceError, sorted_series, to_si
from lfbl_data.errors import first_line
from lfbl_data.reader import check_source_file

ACKERMANN_MSGS = {
    "ackermann_msgs/msg/AckermannDrive": (
        "float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\nfloat32 acceleration\n"
        "float32 jerk\n"
    ),
    "ackermann_msgs/msg/AckermannDriveStamped": (
        "std_msgs/Header header\nackermann_msgs/AckermannDrive drive\n"
    ),
}
"""ackermann_msgs, the racecar command message, which rosbags' type store does not ship."""


def typestore():
    """rosbags' ROS 2 type store with ackermann_msgs added."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in ACKERMANN_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _field(message: object, path: str, topic: str, msgtype: str) -> object:
    value = message
    for part in path.split("."):
        if not hasattr(value, part):
            known = [k for k in getattr(value, "__dataclass_fields__", {}) if not k.startswith("_")]
            raise ImportMapError(
                f"field {path!r} is not in topic {topic}'s {msgtype}: {part!r} is not one of "
                f"{', '.join(known) or 'its fields'}"
            )
        value = getattr(value, part)
    return value


def _number(value: object, path: str, topic: str) -> list[float]:
    """A field's value as numbers: one, or (x, y, z, w) of a quaternion."""
    if all(hasattr(value, k) for k in ("x", "y", "z", "w")):
        return [float(value.x), float(value.y), float(value.z), float(value.w)]
    if isinstance(value, int | float | np.number) and not isinstance(value, bool):
        return [float(value)]
    raise ImportMapError(f"field {path!r} of topic {topic} is a {type(value).__name__}, not a number")


def _numeric_leaves(message: object, prefix: str = "") -> Iterator[tuple[str, list[float]]]:
    """(dotted path, numbers) of every number in a decoded message: scalars, and quaternions as
    (x, y, z, w); strings and arrays (covariances, images) are left out."""
    for name in getattr(message, "__dataclass_fields__", {}):
        value = getattr(message, name)
        path = f"{prefix}{name}"
        if isinstance(value, bool | str | bytes | list | tuple | np.ndarray) or value is None:
            continue
        if isinstance(value, int | float | np.number):
            yield path, [float(value)]
        elif set(getattr(value, "__dataclass_fields__", {})) == {"x", "y", "z", "w"}:  # a quaternion
            yield path, _number(value, path, "")
        else:
            yield from _numeric_leaves(value, path + ".")


def read_ros2(path: Path, mapping: ImportMap) -> Recording:
    """The mapping's signals from a ROS 2 bag (a folder with metadata.yaml, or an .mcap/.db3 file).

    Raises:
        SourceError: not a bag; ImportMapError: a topic or field the bag does not have.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import ConnectionExtRosbag2  # noqa: F401 - fails early on a broken install

    signals = mapped(mapping.signals)
    topics = dict.fromkeys(s.topic for s in signals.values())
    try:
        reader = AnyReader([Path(path)], default_typestore=typestore())
        reader.open()
    except Exception as err:  # rosbags raises its own errors and OSError for whatever it cannot read
        raise SourceError(f"{path} is not a readable ROS 2 bag ({first_line(err)})") from None
    try:
        found = {c.topic: c for c in reader.connections}
        if missing := [t for t in topics if t not in found]:
            listing = ", ".join(f"{t} ({c.msgtype})" for t, c in sorted(found.items()))
            raise ImportMapError(
                f"topic {missing[0]!r} named by the mapping is not in {path}; its topics: {listing}"
            )
        fields_of = {
            t: list(dict.fromkeys(s.field for s in signals.values() if s.topic == t)) for t in topics
        }
        raw = _read_topics(reader, [found[t] for t in topics], fields_of, mapping.time.stamp, path)
    finally:
        reader.close()
    columns = {(r.name, f): (r.time_ns, column) for r in raw for f, column in r.values.items()}
    series = {}
    for name, s in signals.items():
        time_ns, column = columns[(s.topic, s.field)]
        if (s.unit == "quaternion") != (column.ndim == 2):
            kind = "a quaternion" if column.ndim == 2 else "a number"
            raise ImportMapError(
                f"signals.{name}: field {s.field!r} of {s.topic} is {kind}; set its unit accordingly "
                f"({'quaternion' if column.ndim == 2 else 'not quaternion'})"
            )
        series[name] = sorted_series(time_ns, to_si(name, s, column))
    return Recording(series, raw)


def _read_topics(
    reader, connections: list, fields_of: dict[str, list[str]], stamp: str, path: Path
) -> list[RawTopic]:
    """Every message of ``connections``: its time stamp (the header's or the bag's, by ``stamp``) and
    the ``fields_of`` its topic, as columns per topic."""
    stamps: dict[str, list[int]] = {c.topic: [] for c in connections}
    values = {c.topic: {f: [] for f in fields_of[c.topic]} for c in connections}
    extra: dict[str, dict[str, int]] = {}
    for connection, received, data in reader.messages(connections=connections):
        topic = connection.topic
        try:
            message = reader.deserialize(data, connection.msgtype)
        except Exception as err:  # a message of another type than its connection says
            raise SourceError(f"{path}: a {topic} message does not decode ({first_line(err)})") from None
        header = getattr(message, "header", None)
        if stamp == "header" and header is not None:
            received = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        stamps[topic].append(received)
        for f in fields_of[topic]:
            values[topic][f].append(_number(_field(message, f, topic, connection.msgtype), f, topic))
        # every other number of the topic too, so lfbl-import log can map a field this import did not
        leaves = dict(_numeric_leaves(message))
        if topic not in extra:  # one message type per topic: its first message names the fields
            extra[topic] = {f: len(v) for f, v in leaves.items() if f not in values[topic]}
            values[topic] |= {f: [] for f in extra[topic]}
        for f, width in extra[topic].items():
            values[topic][f].append(leaves.get(f, [float("nan")] * width))
    raw = []
    for topic, times in stamps.items():
        if not times:
            raise SourceError(f"{path}: topic {topic} holds no messages")
        columns = {f: np.asarray(v, dtype=float) for f, v in values[topic].items()}
        columns = {f: c[:, 0] if c.shape[1] == 1 else c for f, c in columns.items()}
        raw.append(RawTopic(topic, np.asarray(times, dtype=np.int64), columns))
    return raw


def _raw_topics(path: Path, topics: set[str]) -> tuple[dict[str, RawTopic], list[str]]:
    """The raw ``topics`` of an imported log as columns by the source's names, through lfbl's checked
    scan: a log cut short or damaged gives the messages that pass their checks, and a warning (as
    read_log). Format 3's raw topics are CDR (:mod:`lfbl_data.raw`); earlier logs' are JSON."""
    from mcap.records import Channel, Message

    from lfbl_data.cdr import CdrError
    from lfbl_data.framing import RawMessage
    from lfbl_data.records import checked_file_records
    from lfbl_data.scan import ScanReport

    report = ScanReport(file_size=Path(path).stat().st_size)
    channels: dict[int, Channel] = {}
    stamps: dict[str, list[int]] = {t: [] for t in topics}
    payloads: dict[str, list[bytes]] = {t: [] for t in topics}
    try:
        for _, record in checked_file_records(Path(path), report):
            if isinstance(record, Channel) and record.topic in topics:
                channels[record.id] = record
            elif isinstance(record, RawMessage | Message) and record.channel_id in channels:
                topic = channels[record.channel_id].topic
                stamps[topic].append(record.log_time)
                payloads[topic].append(record.data)
        found = {c.topic: c for c in channels.values()}
        raw = {
            t: _raw_topic(found[t], np.asarray(stamps[t], dtype=np.int64), payloads[t])
            for t in sorted(topics)
            if payloads[t]
        }
    except (ValueError, CdrError) as err:
        raise SourceError(
            f"{path} is not a readable log written by lfbl-import ({first_line(err)})"
        ) from None
    damage = []
    if report.damage or not report.complete:
        what = f"has {len(report.damage)} damaged stretch(es)" if report.damage else "is cut short"
        damage.append(
            f"{path} {what}: the raw topics' messages that pass their checks are imported ('lfbl-collect "
            "recover' rewrites the log)"
        )
    return raw, damage


def _raw_topic(channel, time_ns: np.ndarray, payloads: list[bytes]) -> RawTopic:
    from lfbl_data.raw import RawLayout
    from lfbl_data.schema import RAW_PREFIX

    name = channel.topic.removeprefix(RAW_PREFIX + "/")
    if channel.message_encoding == "cdr":
        return RawTopic(name, time_ns, RawLayout.of_channel(channel.topic, channel.metadata).decode(payloads))
    import orjson

    return RawTopic(name, time_ns, _json_columns([orjson.loads(p) for p in payloads]))


def read_imported(path: Path, mapping: ImportMap) -> Recording:
    """The mapping's signals from the raw topics of a log lfbl-import wrote (``/lfbl/raw/odom`` for a
    bag's ``/odom``, ``/lfbl/raw/csv`` for a CSV's columns), so an import can be redone with another
    mapping without the source.

    Raises:
        SourceError: the file is not an imported log; ImportMapError: a field it does not hold.
    """

    from lfbl_data.schema import raw_topic

    signals = mapped(mapping.signals)
    topics = {raw_topic(s.topic or "csv") for s in signals.values()}
    raw, damage = _raw_topics(path, topics)
    if (empty := sorted(topics - set(raw))) and damage:
        raise SourceError(
            f"{path} is cut short or damaged before its raw topic {empty[0]} (lfbl-import writes it after "
            "the steps), so there is nothing to map again: import the source itself with lfbl-import csv|ros2"
        )
    if empty:
        raise SourceError(
            f"{path} holds no raw topic {empty[0]}: import the source with lfbl-import csv|ros2"
        )
    series = {}
    for name, s in signals.items():
        topic = raw[raw_topic(s.topic or "csv")]
        column = topic.values.get(s.field)
        if column is None or np.isnan(column).all():
            raise ImportMapError(
                f"field {s.field!r} of signals.{name} is not in {path}'s {raw_topic(topic.name)}"
            )
        if (s.unit == "quaternion") != (column.ndim == 2):
            kind = "a quaternion" if column.ndim == 2 else "a number"
            raise ImportMapError(
                f"signals.{name}: field {s.field!r} of {raw_topic(topic.name)} is {kind}; set its unit "
                f"accordingly ({'quaternion' if column.ndim == 2 else 'not quaternion'})"
            )
        series[name] = sorted_series(topic.time_ns, to_si(name, s, column))
    return Recording(series, list(raw.values()), damage)


def _leaves(message: dict, prefix: str = "") -> dict[str, object]:
    """A JSON raw message's values by dotted path; a quaternion {x, y, z, w} is one leaf."""
    out: dict[str, object] = {}
    for key, value in message.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and set(value) != set("xyzw"):
            out.update(_leaves(value, path + "."))
        else:
            out[path] = value
    return out


def _json_columns(messages: list[dict]) -> dict[str, np.ndarray]:
    """Earlier logs' JSON raw messages as columns (a field a message leaves out is NaN there)."""
    rows = [_leaves(m) for m in messages]
    paths = list(dict.fromkeys(p for row in rows for p in row))
    columns = {}
    for path in paths:
        values = [row.get(path) for row in rows]
        if any(isinstance(v, dict) for v in values):
            columns[path] = np.array([[v[k] for k in "xyzw"] if v else [np.nan] * 4 for v in values], float)
        else:
            columns[path] = np.array([np.nan if v is None else v for v in values], float)
    return columns


EARTH_RADIUS = 6_371_008.8
"""The mean Earth radius [m] (IUGG)."""


def _project(signals: dict[str, Series]) -> None:
    """GPS longitude and latitude [deg] → metres east and north of the first sample, in place
    (equirectangular about the first sample's latitude)."""
    lon, lat = signals["position_x"], signals["position_y"]
    if not (np.abs(lat.values) <= 90).all() or not (np.abs(lon.values) <= 180).all():
        raise SourceError(
            "signals.position_* are not longitude and latitude in degrees (|lat| ≤ 90, |lon| ≤ 180)"
        )
    lon0, lat0 = np.radians(lon.values[0]), np.radians(lat.values[0])
    east = EARTH_RADIUS * np.cos(lat0) * (np.radians(lon.values) - lon0)
    north = EARTH_RADIUS * (np.radians(lat.values) - lat0)
    signals["position_x"], signals["position_y"] = Series(lon.time_ns, east), Series(lat.time_ns, north)


def read_source(kind: str, path: Path, mapping: ImportMap) -> Recording:
    """The recording of a ``csv`` file, a ``ros2`` bag or the raw topics of an imported ``log``."""
    if not Path(path).is_dir():  # a folder is refused below (a bag is one)
        check_source_file(Path(path), {"csv": "CSV file", "ros2": "ROS 2 bag", "log": "log file"}[kind])
    if kind != "ros2" and Path(path).is_dir():
        raise IsADirectoryError(
            f"{path} is a folder: give the {'CSV' if kind == 'csv' else 'log'} file itself"
        )
    readers = {"csv": read_csv, "ros2": read_ros2, "log": read_imported}
    recording = readers[kind](path, mapping)
    if mapping.signals.position_x is not None and mapping.signals.position_x.unit == GEODETIC["position_x"]:
        _project(recording.signals)
    for name, series in recording.signals.items():
        if len(series.time_ns) < 2:
            raise SourceError(
                f"{path}: signals.{name} has {len(series.time_ns)} usable sample(s){_why(series)}"
            )
    return recording


def _why(series: Series) -> str:
    """Why a signal has too few samples, and what to check."""
    if series.repeated:
        return (
            f": {series.repeated + len(series.time_ns):,} samples share {len(series.time_ns)} time stamp(s); "
            "check that time.field names the time column and that it changes from row to row"
        )
    if series.infinite:
        return f": {series.infinite:,} of its values are ±inf; map a column of finite numbers"
    return ": its column is empty or holds no numbers; map a column with values"
