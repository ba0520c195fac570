"""Plausibility checks of an import: do the mapped signals tell one story?

A mapping written from a column list alone gets units and frames wrong in ways no single signal
shows: positions in mm, a heading in degrees declared as radians, world velocities declared as body
ones, a yaw rate of the wrong sign. Each check compares two signals that measure the same motion, on
the grid times the episodes keep: where a unit's factor or one fix (x and y swapped, the other frame,
a flipped sign) explains the disagreement it refuses, naming the key to set; where they disagree less
it returns a warning with the figure. docs/recorded.md tables every pair.
"""

from __future__ import annotations

import math

import numpy as np

from collectors.recorded.align import Cut, Grid
from collectors.recorded.mapping import EXTRAS, KIND, STATES, UNITS, ImportMap
from collectors.recorded.series import Series, SourceError
from collectors.recorded.state import body_velocity

RATIO = (0.8, 1.25)
"""Two measures of one quantity whose medians differ by more than this ratio are flagged."""
ANGLE = 0.35
"""A median angle [rad] (20°) between the heading's and the positions' direction of travel that is
flagged."""


def _episode_arrays(grid: Grid, cut: Cut, dt: float) -> dict[str, np.ndarray]:
    """Per kept grid time: the positions' velocity (central differences within each episode) and the
    mapped signals."""
    parts: dict[str, list[np.ndarray]] = {}
    for first, last in cut.episodes:
        values = {n: v[first : last + 1] for n, v in grid.values.items()}
        if last - first < 2:
            continue
        parts.setdefault("dx", []).append(np.gradient(values["position_x"], dt))
        parts.setdefault("dy", []).append(np.gradient(values["position_y"], dt))
        parts.setdefault("dpsi", []).append(np.gradient(values["heading"], dt))
        for name, value in values.items():
            parts.setdefault(name, []).append(value)
    return {name: np.concatenate(v) for name, v in parts.items()}


def rate_warnings(signals: dict[str, Series], rate: float) -> list[str]:
    """A warning where the grid is much finer than the fastest state signal is sampled: its steps
    only interpolate between samples (and every learner's step is 1/rate)."""
    spacing = {
        n: float(np.median(np.diff(s.time_ns))) / 1e9
        for n, s in signals.items()
        if n in STATES and len(s.time_ns) > 2
    }
    if not spacing:
        return []
    name = min(spacing, key=spacing.get)
    if rate * spacing[name] <= FINE_GRID:
        return []
    return [
        f"align.rate = {rate:g} Hz puts {rate * spacing[name]:.0f} grid steps between two samples of the "
        f"fastest state signal ({name}, {1 / spacing[name]:.3g} Hz): the steps between only interpolate; "
        f"a rate near {1 / spacing[name]:.3g} Hz is usual"
    ]


FINE_GRID = 4.0
"""Grid steps per sample of the fastest state signal beyond which the import warns."""


def clock_warnings(signals: dict[str, Series]) -> list[str]:
    """A warning per set of signals whose source time stamps ran backwards or repeated (they were
    sorted and merged to the last sample, which may hide a clock jump or two sources on one topic)."""
    counts: dict[tuple[int, int], list[str]] = {}
    for name, series in signals.items():
        if series.out_of_order or series.repeated:
            counts.setdefault((series.out_of_order, series.repeated), []).append(name)
    return [
        f"{', '.join(names)}: {back:,} samples came after a later time stamp (sorted into place) and "
        f"{same:,} repeated an earlier one (the last of each kept); if the source's clock jumped, cut "
        "the log there or pick another time field (time.field, time.stamp)"
        for (back, same), names in counts.items()
    ]


ACCEL_LIMIT = 30.0
"""A commanded acceleration beyond 3 g [m/s²] in more than 1 % of the samples is flagged."""


def value_warnings(signals: dict[str, Series]) -> list[str]:
    """A warning per signal with ±inf samples (dropped) and for an acceleration beyond any car's."""
    warnings = [
        f"{name}: {series.infinite:,} samples were ±inf and were dropped (as empty cells are)"
        for name, series in signals.items()
        if series.infinite
    ]
    if "accel" in signals and len(values := np.abs(signals["accel"].values)):
        if (top := float(np.percentile(values, 99))) > ACCEL_LIMIT:
            warnings.append(
                f"signals.accel reaches {top:.3g} m/s² in 1 % of its samples, beyond what a car does: "
                "check its unit and scale"
            )
    return warnings


class UnitError(SourceError):
    """Two measures disagree by the factor of a unit read as another (the fix names the unit)."""


LIMITS = {
    "angle": (
        0.5 * np.pi,
        "rad",
        "the ±90° no front wheel steers and no car rolls to",
        "degrees read as radians?",
    ),
    "speed": (150.0, "m/s", "540 km/h, beyond any car's", "km/h read as m/s?"),
    "angular rate": (20.0, "rad/s", "three turns a second, beyond a spinning car's", "deg/s read as rad/s?"),
    "length": (5e7, "m", "beyond the Earth's circumference", "mm read as m?"),
}
"""Per kind of signal: the size no sample of a car's log reaches, its unit, why, and a likely slip."""
GLITCHES = 0.01
"""Up to this share of a signal's samples beyond its limit are dropped as glitches (with a warning);
more means the unit or scale is wrong, and the import is refused."""


FEATURE_SLACK = 10.0
"""A measured feature (``EXTRAS``: IMU, roll, wheel speeds) beyond its limit by less than this factor
is kept with a warning (a public racecar log's "roll" spans ±2.3 rad); beyond it, the column is not
that signal at all."""


def check_ranges(signals: dict[str, Series]) -> tuple[list[str], str | None]:
    """Drop the few samples beyond any car's (``LIMITS``) with a warning; for a signal with more (a
    unit read wrongly, e.g. degrees as radians, or a column that is not the signal), the refusal to
    raise once the unit checks had their say. Returns (warnings, refusal or None)."""
    warnings = []
    for name, series in signals.items():
        if KIND.get(name) not in LIMITS or not len(series.values):
            continue
        limit, unit, why, slip = LIMITS[KIND[name]]
        beyond = np.abs(series.values) >= limit
        if not beyond.any():
            continue
        top = float(np.abs(series.values).max())
        problem = (
            f"signals.{name} reaches {top:.4g} {unit} in {beyond.sum():,} of {len(beyond):,} samples, at "
            f"or beyond {limit:g} {unit} ({why}): check its unit ({slip}) and scale, and that its field "
            f"is the {name.replace('_', ' ')}"
        )
        if name in EXTRAS and top < FEATURE_SLACK * limit:  # a feature the learners may weigh down
            warnings.append(f"{problem}; kept (the learners read it as a feature only)")
            continue
        if beyond.mean() > GLITCHES:
            return warnings, problem
        series.time_ns, series.values = series.time_ns[~beyond], series.values[~beyond]
        warnings.append(
            f"signals.{name}: dropped {beyond.sum():,} sample(s) at or beyond {limit:g} {unit} (up to "
            f"{top:.3g}; {why}) as glitches"
        )
    return warnings, None


UNIT_TOLERANCE = 1.05
"""A disagreement within this factor of a unit conversion is taken as that unit read wrongly (the
IAC logs' signals, each read in the wrong unit, land within 4 % of the conversion's factor)."""


def unit_explaining(ratio: float, kind: str, declared: str, inverse: bool) -> tuple[str, float] | None:
    """The unit of ``kind`` that, read as the ``declared`` one, makes one measure ``ratio`` times
    another (``ratio`` is the conversion factor, or with ``inverse`` its reciprocal), with how far
    off (|log|) the ratio is; None where none is within :data:`UNIT_TOLERANCE`."""
    units = UNITS[kind]
    if declared not in units or not (ratio > 0 and math.isfinite(ratio)):
        return None
    best = None
    for name, factor in units.items():
        if name in (declared, "quaternion") or factor == units[declared]:  # a unit read as itself
            continue
        expected = units[declared] / factor if inverse else factor / units[declared]
        off = abs(math.log(ratio / expected))
        if off < math.log(UNIT_TOLERANCE) and (best is None or off < best[1]):
            best = (name, off)
    return best


def _unit(signals, name: str) -> str | None:
    """The unit the mapping declares for signal ``name``; None where it maps no such signal (derived)."""
    signal = getattr(signals, name, None)
    return None if signal is None else signal.unit


def refuse_a_unit(ratio: float, what: str, candidates: list[tuple[str, str, str, bool]]) -> None:
    """Refuse an import whose two measures disagree by the factor of a unit read wrongly.

    ``candidates``: (signals named, unit kind, declared unit, inverse) in the order to suspect them.

    Raises:
        SourceError: naming the unit and the key to set.
    """
    found = []
    for names, kind, declared, inverse in candidates:
        if declared is not None and (hit := unit_explaining(ratio, kind, declared, inverse)):
            found.append((hit, names, declared))
    if not found:
        return
    (unit, _), names, declared = min(found, key=lambda f: f[0][1])
    keys = " and ".join(f'signals.{n}.unit = "{unit}"' for n in names.split(","))
    verb = "are" if "," in names else "is"
    raise UnitError(
        f"{what} ({ratio:.4g}×, the factor between {unit} and {declared}): {verb} "
        f"{names.replace(',', ' and ')} in {unit}? set {keys}"
    )


def consistency_warnings(grid: Grid, cut: Cut, mapping: ImportMap) -> list[str]:
    """Warnings where the signals disagree (see the module docstring); empty when they agree.

    Raises:
        SourceError: where two signals disagree by the factor of a unit read wrongly, naming it.
    """
    dt = 1.0 / mapping.align.rate
    a = _episode_arrays(grid, cut, dt)
    if not a:
        return []
    forward, left = body_velocity(a, mapping.signals.velocity_frame)
    warnings = _speed_warnings(a, np.hypot(forward, left), mapping)
    warnings += _wheel_warnings(a, np.hypot(forward, left), mapping)
    heading = _heading_warnings(a, forward, left, mapping)
    warnings += heading + _yaw_rate_warnings(a, mapping, heading_agrees=not heading)
    warnings += _lag_warnings(a, forward, dt)
    if heading:  # the steering and the acceleration are read against a motion the mapping garbled
        return warnings
    return warnings + _steering_warnings(a, forward, mapping) + _accel_warnings(a, forward, dt)


def _speed_warnings(a: dict, measured: np.ndarray, mapping: ImportMap) -> list[str]:
    """The positions' speed against the velocities'."""
    moving = np.hypot(a["dx"], a["dy"])
    ratio = float(np.median(moving) / max(np.median(measured), 1e-9))
    sig = mapping.signals
    what = (
        f"the positions move at {np.median(moving):.3g} m/s (median) but the velocities say "
        f"{np.median(measured):.3g} m/s"
    )
    refuse_a_unit(
        ratio,
        what,
        [
            ("position_x,position_y", "length", _unit(sig, "position_x"), True),
            ("velocity_x,velocity_y", "speed", _unit(sig, "velocity_x"), False),
        ],
    )
    if RATIO[0] <= ratio <= RATIO[1]:
        return []
    return [f"{what} ({ratio:.3g}×): check the units of signals.position_* and signals.velocity_*"]


def _travel_error(
    a: dict, forward: np.ndarray, left: np.ndarray, dx: np.ndarray, dy: np.ndarray, fast
) -> float:
    """The median angle between where the positions go and where heading and velocities say."""
    c, s = np.cos(a["heading"]), np.sin(a["heading"])
    travel = np.arctan2(s * forward + c * left, c * forward - s * left)  # R(ψ)·v at the measured point
    direction = np.arctan2(dy, dx)
    return float(np.median(np.abs(np.angle(np.exp(1j * (direction[fast] - travel[fast]))))))


def _heading_warnings(a: dict, forward: np.ndarray, left: np.ndarray, mapping: ImportMap) -> list[str]:
    """The heading (turning the velocities into the world) against where the positions go; where x
    and y swapped, or the other velocity frame, makes them agree, the import is refused naming it."""
    moving = np.hypot(a["dx"], a["dy"])
    fast = moving > max(mapping.episodes.min_speed, 0.2 * float(np.median(moving)))
    if fast.sum() <= 10:
        return []
    error = _travel_error(a, forward, left, a["dx"], a["dy"], fast)
    if error <= ANGLE:
        return []
    other = "world" if mapping.signals.velocity_frame == "body" else "body"
    fixes = {  # what each would make of the angle; the frame only matters where velocities are mapped
        "x and y swapped": (_travel_error(a, forward, left, a["dy"], a["dx"], fast), "swap the fields of "
                            "signals.position_x and signals.position_y"),
        f"velocities in the {other} frame": (
            _travel_error(a, *body_velocity(a, other), a["dx"], a["dy"], fast)
            if mapping.signals.velocity_x is not None else math.inf,
            f'set signals.velocity_frame = "{other}"',
        ),
    }  # fmt: skip
    what, (fixed, advice) = min(fixes.items(), key=lambda f: f[1][0])
    if fixed <= ANGLE / 2:
        raise SourceError(
            f"the heading (with the velocities) points {np.degrees(error):.0f}° (median) away from where "
            f"the positions go, {np.degrees(fixed):.0f}° with {what}: {advice}"
        )
    return [
        f"the heading (with the velocities) points {np.degrees(error):.0f}° (median) away from where the "
        "positions go: check signals.heading's unit and offset, and signals.velocity_frame"
    ]


def _yaw_rate_warnings(a: dict, mapping: ImportMap, heading_agrees: bool) -> list[str]:
    """The yaw rate against the heading's rate of change; where they differ by a unit's factor, the
    heading is suspected first unless it agrees with where the positions go."""
    if "yaw_rate" not in a:
        return []
    turning = np.abs(a["dpsi"]) > np.percentile(np.abs(a["dpsi"]), 50)
    if turning.sum() <= 10:
        return []
    rate, derived = a["yaw_rate"][turning], a["dpsi"][turning]
    sign = float(np.mean(np.sign(rate) * np.sign(derived)))
    scale = float(np.median(np.abs(rate)) / max(np.median(np.abs(derived)), 1e-9))
    sig = mapping.signals
    suspects = [("yaw_rate", "angular rate", _unit(sig, "yaw_rate"), True)]
    if not heading_agrees:
        suspects.insert(0, ("heading", "heading", _unit(sig, "heading"), False))
    refuse_a_unit(scale, "signals.yaw_rate is a fixed multiple of the heading's rate of change", suspects)
    if sign < -FLIPPED:
        raise SourceError(
            f"signals.yaw_rate turns the other way than the heading on {(1 - sign) / 2:.0%} of the turning "
            "steps: its sign is flipped? set signals.yaw_rate.scale = -1"
        )
    if sign < 0:
        return ["signals.yaw_rate turns the other way than the heading does on most steps: check its sign"]
    if not RATIO[0] <= scale <= RATIO[1]:
        return [f"signals.yaw_rate is {scale:.3g}× the heading's rate of change (median): check its unit"]
    return []


FLIPPED = 0.5
"""Two signals whose signs disagree on 75 % of the steps or more (a mean sign product under −0.5) are
taken as one of them flipped."""


def _wheel_warnings(a: dict, speed: np.ndarray, mapping: ImportMap) -> list[str]:
    """Each mapped wheel speed against the car's speed: a wheel in km/h declared m/s reads 3.6× V."""
    names = [n for n in ("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr") if n in a]
    moving = speed > max(mapping.episodes.min_speed, 1.0)
    if not names or moving.sum() <= 10:
        return []
    wheels = np.median([np.abs(a[n][moving]) for n in names], axis=0)
    ratio = float(np.median(wheels) / np.median(speed[moving]))
    what = f"the wheel speeds ({', '.join(names)}) are a fixed multiple of the car's speed (median)"
    declared = _unit(mapping.signals, names[0])
    refuse_a_unit(ratio, what, [(",".join(names), "speed", declared, True)])
    if RATIO[0] <= ratio <= RATIO[1]:
        return []
    return [
        f"the wheel speeds read {ratio:.3g}× the car's speed (median of {', '.join(names)}): check their "
        "unit and scale (a wheel speed in rad/s needs scale = the wheel's radius)"
    ]


def _steering_warnings(a: dict, forward: np.ndarray, mapping: ImportMap) -> list[str]:
    """The steering angle against the yaw rate: it must move, turn the car its own way, and turn it
    about as much as the geometry says (ψ̇ ≈ V·tan δ / (l_r + l_f), less where the tyres slip)."""
    if "steering" not in a:
        return []
    steering = a["steering"]
    if np.ptp(steering) == 0:
        raise SourceError(
            f"signals.steering is {steering[0]:g} rad on every step the import keeps: no learner can tell "
            "what it does; check that its field is the steering command (not an empty or constant column)"
        )
    rate = a.get("yaw_rate", a["dpsi"])
    turning = (np.abs(steering) > np.percentile(np.abs(steering), 50)) & (np.abs(forward) > 1.0)
    if turning.sum() <= 10:
        return []
    sign = float(np.mean(np.sign(steering[turning]) * np.sign(rate[turning] * np.sign(forward[turning]))))
    if sign < -FLIPPED:
        raise SourceError(
            f"signals.steering turns the car the other way than it goes on {(1 - sign) / 2:.0%} of the "
            "steps it steers most: its sign is flipped (left is positive)? set signals.steering.scale = -1"
        )
    kinematic = forward * np.tan(steering) / (mapping.vehicle.l_r + mapping.vehicle.l_f)
    follows = float(np.corrcoef(kinematic, rate)[0, 1]) if kinematic.std() > 0 and rate.std() > 0 else 0.0
    size = float(np.median(np.abs(rate[turning])) / max(np.median(np.abs(kinematic[turning])), 1e-12))
    if follows < FOLLOWS:
        return [
            f"signals.steering hardly follows the yaw rate (correlation {follows:.2f} of V·tan δ / L with "
            "it): is its field the front wheels' steering angle?"
        ]
    if not STEERING_SIZE[0] <= size <= STEERING_SIZE[1]:
        return [
            f"the car turns {size:.3g}× as fast as signals.steering says through the geometry (yaw rate "
            "against V·tan δ / (l_r + l_f), median): check its unit and scale (a steering-wheel angle "
            "needs scale = 1 / the steering ratio) and vehicle.l_r, vehicle.l_f"
        ]
    return []


FOLLOWS = 0.3
"""A steering angle whose kinematic yaw rate correlates less than this with the measured one is
taken as another signal."""
STEERING_SIZE = (0.3, 3.0)
"""The yaw rate over the steering's kinematic one (median, where it steers): outside, a unit, scale
or geometry is wrong (understeer keeps a real car within)."""
ACCEL_GAIN = (0.25, 4.0)
"""The speed's rate over the acceleration signal (a least-squares slope): outside, its unit or scale
is wrong; a negative slope is a flipped sign."""


def _accel_warnings(a: dict, forward: np.ndarray, dt: float) -> list[str]:
    """Each acceleration signal (the command, a measured one) against the speed's rate of change."""
    speed_rate = np.gradient(forward, dt)
    warnings = []
    for name in ("accel", "accel_x"):
        if name not in a or a[name].std() == 0:
            continue
        design = np.c_[a[name], np.ones_like(forward), forward]  # drag as an offset and a linear term
        slope = float(np.linalg.lstsq(design, speed_rate, rcond=None)[0][0])
        if slope < 0:
            raise SourceError(
                f"the car slows down where signals.{name} says it speeds up (the speed's rate is "
                f"{slope:.3g}× it): its sign is flipped? set signals.{name}.scale = -1"
            )
        if not ACCEL_GAIN[0] <= slope <= ACCEL_GAIN[1]:
            warnings.append(
                f"the car's speed changes at {slope:.3g}× signals.{name} (least squares): check its unit and "
                "scale (an acceleration in g needs scale = 9.81) and that its field is the acceleration"
            )
    return warnings


LAG = 0.25
"""[s] A yaw rate that matches the heading's rate of change best this much later or earlier, or a
steering angle that matches the yaw rate best this much after the car turned (a car turns after it
steers), is taken as stamped by another clock: a lagged column."""


def _best_lag(x: np.ndarray, y: np.ndarray, most: int) -> tuple[int, float, float]:
    """The shift k (|k| ≤ ``most``) at which the changes of x[t] best match those of y[t + k]
    (correlation of the differences, which a slowly varying signal does not blur), with the
    correlation there and at no shift."""
    dx, dy = np.diff(x), np.diff(y)

    def corr(k: int) -> float:
        a, b = (dx[: len(dx) - k], dy[k:]) if k >= 0 else (dx[-k:], dy[: len(dy) + k])
        return float(np.corrcoef(a, b)[0, 1]) if len(a) > 10 and a.std() > 0 and b.std() > 0 else -1.0

    scores = {k: corr(k) for k in range(-most, most + 1)}
    best = max(scores, key=scores.get)
    return best, scores[best], scores[0]


def _lag_warnings(a: dict, forward: np.ndarray, dt: float) -> list[str]:
    """The yaw rate against the heading's rate of change, the steering against the yaw rate: a
    column shifted in time by a fraction of a second or more matches best at that shift."""
    most, warnings, rate = round(2.0 / dt), [], a["dpsi"]
    clear = max(0.05, 6 / np.sqrt(len(rate)))  # well above what the best of 2·most noisy shifts gains
    if "yaw_rate" in a:
        lag, matched, unshifted = _best_lag(a["dpsi"], a["yaw_rate"], most)
        if abs(lag) * dt >= LAG and matched - unshifted > clear:
            warnings.append(
                _lag_line("signals.yaw_rate", "the heading's rate of change", lag * dt, matched, unshifted)
            )
        else:
            rate = a["yaw_rate"]
    if "steering" in a:
        lag, matched, unshifted = _best_lag(rate, a["steering"] * forward, most)
        if lag * dt >= LAG and matched - unshifted > clear:
            warnings.append(_lag_line("signals.steering", "the yaw rate", lag * dt, matched, unshifted))
    return warnings


def _lag_line(name: str, other: str, seconds: float, matched: float, unshifted: float) -> str:
    when = "after" if seconds > 0 else "before"
    return (
        f"{name} matches {other} best {abs(seconds):.2f} s {when} it (correlation of their changes "
        f"{matched:.2f} there, {unshifted:.2f} at no shift): its time stamps are off by that much; shift "
        "its column, or take both from one clock"
    )
