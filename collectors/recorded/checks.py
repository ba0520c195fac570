"""Plausibility checks of an import: do the mapped signals tell one story?

A mapping written from a column list alone gets units and frames wrong in ways no single signal
shows: positions in mm, a heading in degrees declared as radians, world velocities declared as body
ones, a yaw rate of the wrong sign. Each check compares two signals that measure the same motion, on
the grid times the episodes keep, and returns a warning naming the keys to look at.
"""

from __future__ import annotations

import numpy as np

from collectors.recorded.align import Cut, Grid
from collectors.recorded.mapping import ImportMap
from collectors.recorded.sources import Series, SourceError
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


STEERING_LIMIT = 0.5 * np.pi
"""No front wheel steers a quarter turn or more: beyond it, the unit or scale is wrong."""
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


def check_steering(signals: dict[str, Series]) -> None:
    """Refuse a steering angle no front wheel reaches (a unit read wrongly, e.g. degrees as radians).

    Raises:
        SourceError: some steering sample is at or beyond ±90°.
    """
    if "steering" not in signals or not len(signals["steering"].values):
        return
    top = float(np.abs(signals["steering"].values).max())
    if top >= STEERING_LIMIT:
        raise SourceError(
            f"signals.steering reaches {top:.4g} rad ({np.degrees(top):.4g}°), at or beyond the ±90° no "
            "front wheel steers: check its unit (degrees read as radians?) and scale"
        )


def consistency_warnings(grid: Grid, cut: Cut, mapping: ImportMap) -> list[str]:
    """Warnings where the signals disagree (see the module docstring); empty when they agree."""
    dt = 1.0 / mapping.align.rate
    a = _episode_arrays(grid, cut, dt)
    if not a:
        return []
    warnings = []
    moving = np.hypot(a["dx"], a["dy"])
    forward, left = body_velocity(a, mapping.signals.velocity_frame)
    measured = np.hypot(forward, left)
    ratio = float(np.median(moving) / max(np.median(measured), 1e-9))
    if not RATIO[0] <= ratio <= RATIO[1]:
        warnings.append(
            f"the positions move at {np.median(moving):.3g} m/s (median) but the velocities say "
            f"{np.median(measured):.3g} m/s ({ratio:.3g}×): check the units of signals.position_* and "
            "signals.velocity_*"
        )
    psi = a["heading"]
    direction = np.arctan2(a["dy"], a["dx"])
    c, s = np.cos(psi), np.sin(psi)
    travel = np.arctan2(s * forward + c * left, c * forward - s * left)  # R(ψ)·v at the measured point
    fast = moving > max(mapping.episodes.min_speed, 0.2 * float(np.median(moving)))
    if fast.sum() > 10:
        error = np.abs(np.angle(np.exp(1j * (direction[fast] - travel[fast]))))
        if np.median(error) > ANGLE:
            warnings.append(
                f"the heading (with the velocities) points {np.degrees(np.median(error)):.0f}° (median) away "
                "from where the positions go: check signals.heading's unit and offset, and "
                "signals.velocity_frame"
            )
    if "yaw_rate" in a:
        turning = np.abs(a["dpsi"]) > np.percentile(np.abs(a["dpsi"]), 50)
        if turning.sum() > 10:
            rate, derived = a["yaw_rate"][turning], a["dpsi"][turning]
            sign = float(np.median(np.sign(rate) * np.sign(derived)))
            scale = float(np.median(np.abs(rate)) / max(np.median(np.abs(derived)), 1e-9))
            if sign < 0:
                warnings.append(
                    "signals.yaw_rate turns the other way than the heading does: its sign is flipped"
                )
            elif not RATIO[0] <= scale <= RATIO[1]:
                warnings.append(
                    f"signals.yaw_rate is {scale:.3g}× the heading's rate of change (median): check its unit"
                )
    return warnings
