"""The mapping file of ``lfbl-import``: where each lfbl quantity is in a recorded log, in which unit.

A mapping is a TOML file read into :class:`ImportMap` (so ``--set`` and unknown-key checks work as for
every other config). Each signal names its CSV column or its ROS 2 topic and message field, and its
unit; the vehicle geometry places the state's reference point; ``align`` and ``episodes`` say how the
topics are put on one time grid and where episodes are cut.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Annotated, Literal

from lfbl_data.config import ConfigError, Domain

UNITS: dict[str, dict[str, float]] = {
    "length": {"m": 1.0, "cm": 0.01, "mm": 0.001, "km": 1000.0, "ft": 0.3048},
    "angle": {"rad": 1.0, "deg": math.pi / 180},
    "heading": {"rad": 1.0, "deg": math.pi / 180, "quaternion": 1.0},
    "speed": {"m/s": 1.0, "km/h": 1 / 3.6, "mph": 0.44704, "cm/s": 0.01},
    "angular rate": {"rad/s": 1.0, "deg/s": math.pi / 180},
    "acceleration": {"m/s^2": 1.0, "m/s²": 1.0, "g": 9.80665},
    "pedal": {"1": 1.0, "%": 0.01, "kPa": 1.0, "bar": 100.0, "MPa": 1000.0, "psi": 6.894757},
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9},
}
"""Units a signal may be recorded in, per kind, with the factor to SI (pedals: to a fraction or kPa)."""
GEODETIC = {"position_x": "deg_lon", "position_y": "deg_lat"}
"""GPS positions: longitude and latitude in degrees, projected to metres east and north of the first
sample (equirectangular: under a millimetre of error per kilometre of track)."""


@dataclass(frozen=True)
class Signal:
    """Where one quantity is in the source."""

    field: str = ""
    """the CSV column, or the field's path in the topic's message (``pose.pose.position.x``)"""
    topic: str = ""
    """the ROS 2 topic that carries it (bags only)"""
    unit: str = ""
    """the unit it is recorded in (``lfbl-import units`` lists them)"""
    scale: Annotated[float, Domain(nonzero=True, ge=-1e6, le=1e6)] = 1.0
    """a factor applied after the unit, e.g. 1/15 for a steering-wheel angle with a 15:1 ratio"""
    offset: Annotated[float, Domain(ge=-1e6, le=1e6)] = 0.0
    """added after the scale, e.g. a steering sensor's zero"""


@dataclass(frozen=True)
class Signals:
    """The recorded quantities. Position, heading, the steering angle and either the acceleration
    command or the pedals are needed; the rest is optional."""

    position_x: Signal | None = None
    """position x of the measured point, world frame"""
    position_y: Signal | None = None
    """position y of the measured point, world frame"""
    heading: Signal | None = None
    """yaw ψ (rad, deg, or a quaternion message such as ``pose.pose.orientation``)"""
    velocity_x: Signal | None = None
    """velocity of the measured point, x (body frame: forward; or world x, see velocity_frame);
    absent: both velocities are the positions' rate of change (central differences on the grid)"""
    velocity_y: Signal | None = None
    """velocity of the measured point, y (body frame: left); absent: 0 at the measured point"""
    yaw_rate: Signal | None = None
    """yaw rate ψ̇; absent: the heading's derivative"""
    steering: Signal | None = None
    """the commanded front-wheel steering angle δ"""
    accel: Signal | None = None
    """the commanded longitudinal acceleration a"""
    throttle: Signal | None = None
    """the throttle pedal (instead of accel: a pedal map fitted on the log turns pedals into a)"""
    brake: Signal | None = None
    """the brake pedal (with throttle)"""
    accel_x: Signal | None = None
    """measured longitudinal acceleration (an IMU's, body frame); a feature for the learners, not u"""
    accel_y: Signal | None = None
    """measured lateral acceleration (body frame, left); a feature"""
    roll: Signal | None = None
    """roll angle (or the track's bank); a feature"""
    wheel_fl: Signal | None = None
    """front-left wheel speed; a feature (as are wheel_fr, wheel_rl, wheel_rr)"""
    wheel_fr: Signal | None = None
    """front-right wheel speed"""
    wheel_rl: Signal | None = None
    """rear-left wheel speed"""
    wheel_rr: Signal | None = None
    """rear-right wheel speed"""
    velocity_frame: Literal["body", "world"] = "body"
    """the frame velocity_x and velocity_y are given in"""


KIND: dict[str, str] = {
    "position_x": "length",
    "position_y": "length",
    "heading": "heading",
    "velocity_x": "speed",
    "velocity_y": "speed",
    "yaw_rate": "angular rate",
    "steering": "angle",
    "accel": "acceleration",
    "throttle": "pedal",
    "brake": "pedal",
    "accel_x": "acceleration",
    "accel_y": "acceleration",
    "roll": "angle",
    "wheel_fl": "speed",
    "wheel_fr": "speed",
    "wheel_rl": "speed",
    "wheel_rr": "speed",
}
"""Each signal's kind of unit."""
STATES = ("position_x", "position_y", "heading", "velocity_x", "velocity_y", "yaw_rate")
EXTRAS = ("accel_x", "accel_y", "roll", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
"""Measured signals that only reach the learners, as the step's ``measured`` group."""
COMMANDS = ("steering", "accel", "throttle", "brake")


@dataclass(frozen=True)
class Vehicle:
    """The geometry. The state x is taken at the reference point, l_r ahead of the rear axle."""

    l_r: Annotated[float | None, Domain(gt=0, le=100)] = None
    """distance from the reference point (usually the centre of gravity) to the rear axle [m]"""
    l_f: Annotated[float | None, Domain(ge=0, le=100)] = None
    """distance from the reference point to the front axle [m]"""
    sensor_x: Annotated[float, Domain(ge=-100, le=100)] = 0.0
    """where the measured point (the odometry frame) is, along the car from the reference point [m],
    forward positive: −l_r for odometry on the rear axle (F1TENTH's base_link)"""


@dataclass(frozen=True)
class Time:
    """The time stamps."""

    field: str = ""
    """CSV: the time column (needed); bags: unused"""
    unit: str = "s"
    """CSV: the time column's unit (s, ms, us, ns), or datetime for ISO 8601 text"""
    stamp: Literal["header", "receive"] = "header"
    """bags: a message's header.stamp where it has one, or the time the bag received it"""


@dataclass(frozen=True)
class CsvFormat:
    """How a CSV file is laid out (a header row is required)."""

    separator: str = ","
    """the column separator, one character: "," or ";" (a tab: "\\t" in TOML)"""


@dataclass(frozen=True)
class Align:
    """How the signals are put on one time grid."""

    rate: Annotated[float, Domain(ge=1, le=10_000)] = 50.0
    """the grid's rate [Hz]: the imported log's step is 1/rate (a car's dynamics need a step of 1 s or
    less; 25–100 Hz is usual)"""
    states: Literal["linear", "previous"] = "linear"
    """position, heading, velocities, yaw rate: linear interpolation or the last sample"""
    commands: Literal["linear", "previous"] = "previous"
    """steering, acceleration and pedals: the last command sent (a zero-order hold, as the plant
    holds it) or linear interpolation"""
    max_staleness: Annotated[float, Domain(gt=0, le=3600)] = 0.1
    """a grid time whose samples are older than this (previous) or further apart (linear) [s] has no
    value; the episode is cut there"""
    smooth: Annotated[int, Domain(ge=0, le=1001)] = 0
    """Savitzky–Golay window [grid steps, odd; 0: none] applied to the states and the steering angle
    before they are differentiated (order 2; see docs/recorded.md)"""


@dataclass(frozen=True)
class Episodes:
    """Where the recording is cut into episodes."""

    min_speed: Annotated[float, Domain(ge=0, le=1000)] = 0.5
    """below this speed [m/s] the car counts as standing: the episode is cut (the model's inverse has
    a 1/V)"""
    min_duration: Annotated[float, Domain(gt=0, le=86_400)] = 1.0
    """shorter runs are dropped [s]"""
    max_duration: Annotated[float, Domain(ge=0, le=86_400)] = 30.0
    """longer runs are split into episodes of this length [s] (0: never), so held-out episodes
    sample the whole drive"""

    def __post_init__(self) -> None:
        if 0 < self.max_duration < self.min_duration:  # every episode would be cut below the minimum
            raise ValueError(
                f"episodes.min_duration {self.min_duration} s is over episodes.max_duration "
                f"{self.max_duration} s: no episode can be both; lower min_duration or raise max_duration"
            )


@dataclass(frozen=True)
class Outliers:
    """Per-sample glitches in the state signals (collectors/recorded/outliers.py)."""

    repair: bool = True
    """replace each one-sample spike (a heading read across the ±π wrap, a position fix that jumps and
    returns) by its neighbours' mean; false: keep every sample as recorded"""
    threshold: Annotated[float, Domain(gt=0, le=1e6)] = 8.0
    """a spike's second difference exceeds this many robust standard deviations of the signal's own"""


@dataclass(frozen=True)
class ImportMap:
    """``lfbl-import``'s mapping file."""

    signals: Signals = Signals()
    vehicle: Vehicle = Vehicle()
    time: Time = Time()
    csv: CsvFormat = CsvFormat()
    align: Align = Align()
    episodes: Episodes = Episodes()
    outliers: Outliers = Outliers()
    beta: Literal["measured", "steering"] = "measured"
    """the state's slip angle β: from the measured velocities (atan(v_y / v_x) at the reference
    point), or the kinematic one the steering angle gives, atan(l_r / (l_f + l_r) · tan δ) (a car
    whose measured lateral velocity is small and noisy against its steering: docs/recorded.md)"""
    speed_floor: Annotated[float, Domain(gt=0, le=1000)] = 0.1
    """the linearizing controller's V → 0 guard [m/s], as lfbl-collect's controller.speed_floor"""


class ImportMapError(ConfigError):
    """A mapping that cannot describe the source: a missing signal, an unknown unit."""


def mapped(signals: Signals) -> dict[str, Signal]:
    """The signals the mapping names, by quantity."""
    return {
        f.name: getattr(signals, f.name)
        for f in fields(signals)
        if isinstance(getattr(signals, f.name), Signal)
    }


def check_mapping(mapping: ImportMap, source: Literal["csv", "ros2", "log"]) -> None:
    """Refuse a mapping that misses what the import needs, or names units it does not know (``log``:
    re-importing an imported log's raw topics, with the mapping of either kind of source).

    Raises:
        ImportMapError: naming the key and the fix.
    """
    if mapping.vehicle.l_r is None or mapping.vehicle.l_f is None:
        raise ImportMapError(
            "the mapping gives no vehicle geometry: set vehicle.l_r and vehicle.l_f [m] (reference "
            "point to the rear and to the front axle; for a wheelbase L and no better idea, L/2 each)"
        )
    car = mapping.vehicle.l_r + mapping.vehicle.l_f
    if abs(mapping.vehicle.sensor_x) > max(car, 1.0):
        raise ImportMapError(
            f"vehicle.sensor_x = {mapping.vehicle.sensor_x:g} m puts the measured point outside a car whose "
            f"axles are {car:g} m apart (l_r + l_f): it is the odometry frame's distance from the reference "
            f"point along the car, between -{mapping.vehicle.l_r:g} (the rear axle) and "
            f"{mapping.vehicle.l_f:g} (the front); check its sign and unit"
        )
    signals = mapped(mapping.signals)
    needed = ("position_x", "position_y", "heading", "steering")
    if missing := [name for name in needed if name not in signals]:
        raise ImportMapError(
            f"the mapping names no signals.{missing[0]}; the import needs {', '.join(needed)} and "
            "either accel or throttle (with brake); velocities help (else they are the positions' rate)"
        )
    if "accel" not in signals and "throttle" not in signals:
        raise ImportMapError(
            "the mapping names neither signals.accel (a commanded acceleration) nor signals.throttle "
            "(pedals, turned into an acceleration by a pedal map fitted on the log); name one"
        )
    if "accel" in signals and ("throttle" in signals or "brake" in signals):
        raise ImportMapError("the mapping names both signals.accel and pedals: keep one of them")
    if "brake" in signals and "throttle" not in signals:
        raise ImportMapError("the mapping names signals.brake without signals.throttle")
    geodetic = [signals[n].unit == unit for n, unit in GEODETIC.items() if n in signals]
    if any(geodetic) and not all(geodetic):
        raise ImportMapError(
            "signals.position_x.unit = 'deg_lon' and signals.position_y.unit = 'deg_lat' go together "
            "(GPS longitude and latitude); give both or neither"
        )
    _refuse_other_sources_keys(mapping, signals, source)
    for name, signal in signals.items():
        _check_signal(name, signal, source)
    if source == "csv":
        _check_csv(mapping)
    if mapping.align.smooth not in (0,) and (mapping.align.smooth < 5 or mapping.align.smooth % 2 == 0):
        raise ImportMapError(
            f"align.smooth is {mapping.align.smooth}: 0 (none) or an odd window of at least 5"
        )


def _refuse_other_sources_keys(mapping: ImportMap, signals: dict[str, Signal], source: str) -> None:
    """Keys only the other kind of source reads would be dropped without a word (``log`` takes a
    mapping of either kind)."""
    if source == "ros2":
        given = {
            "time.field": mapping.time.field != Time().field,
            "time.unit": mapping.time.unit != Time().unit,
            "csv.separator": mapping.csv.separator != CsvFormat().separator,
        }
        why = (
            "read from a CSV only (lfbl-import csv); a bag's times are its messages' stamps (time.stamp); "
            "is --map a CSV's mapping?"
        )
    elif source == "csv":
        given = {"time.stamp": mapping.time.stamp != Time().stamp}
        given |= {f"signals.{name}.topic": bool(signal.topic) for name, signal in signals.items()}
        why = (
            "read from a ROS 2 bag only (lfbl-import ros2); a CSV has columns (field), not topics; "
            "is --map a bag's mapping?"
        )
    else:
        return
    if keys := [key for key, changed in given.items() if changed]:
        raise ImportMapError(
            f"{', '.join(keys)}: {why}, so the import would be the same without them: drop them"
        )


def _check_signal(name: str, signal: Signal, source: str) -> None:
    """One mapped signal: a known unit for its kind, a field, and a topic where the source has them."""
    units = {**UNITS[KIND[name]], **({GEODETIC[name]: 1.0} if name in GEODETIC else {})}
    if signal.unit not in units:
        raise ImportMapError(
            f"signals.{name}.unit is {signal.unit!r}; a {KIND[name]} is one of {', '.join(units)}"
        )
    if not signal.field:
        where = "its message field's path" if source == "ros2" else "its CSV column"
        raise ImportMapError(f"signals.{name} names no field: set signals.{name}.field to {where}")
    if source == "ros2" and not signal.topic:
        raise ImportMapError(f"signals.{name} names no topic: set signals.{name}.topic (a bag's topic)")
    if signal.unit == "quaternion" and (signal.scale != 1.0 or signal.offset != 0.0):
        raise ImportMapError(
            f"signals.{name}.scale and .offset apply to a number; a quaternion is turned into the yaw as it "
            "is: drop them (a heading offset needs a heading in rad or deg)"
        )
    if source == "csv" and signal.unit == "quaternion":
        raise ImportMapError(
            "signals.heading.unit = 'quaternion' needs a ROS 2 message; a CSV heading is in rad or deg"
        )


def _check_csv(mapping: ImportMap) -> None:
    """A CSV source's separator and time column."""
    if len(mapping.csv.separator) != 1:
        raise ImportMapError(f"csv.separator is {mapping.csv.separator!r}: give one character, e.g. ';'")
    if not mapping.time.field:
        raise ImportMapError("the mapping names no time column: set time.field (and time.unit)")
    if mapping.time.unit not in (*UNITS["time"], "datetime"):
        known = ", ".join((*UNITS["time"], "datetime"))
        raise ImportMapError(f"time.unit is {mapping.time.unit!r}; one of {known}")


def units_table() -> str:
    """The units ``lfbl-import`` knows, one kind a line."""
    lines = [f"{kind:>14}: {', '.join(units)}" for kind, units in UNITS.items()]
    return "\n".join([*lines, "      position: deg_lon (position_x) with deg_lat (position_y): GPS degrees"])
