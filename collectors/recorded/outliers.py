"""Per-sample outliers in a recorded source: a sample that jumps away from both neighbours and back.

A real car's log has glitches no median check sees: a heading sample read across the ±π wrap
(Putnam's CSV: −2.58 rad between −3.137 and +3.137), a position fix that jumps and returns. One such
sample makes ẏ wrong by metres per second for one step, and a handful of steps then carry most of a
held-out loss. A glitch shows in the second difference d_i = s_{i−1} − 2 s_i + s_{i+1} as a local
extreme far beyond the signal's own spread (and beyond a floor in the signal's unit, so smooth, fast
signals are not flagged); such a sample is replaced by the straight line through its neighbours.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from collectors.recorded.series import Series

FLOORS = {"position_x": 0.2, "position_y": 0.2, "heading": 0.05}
"""The smallest second difference a glitch has, per signal, in SI units (m, rad): at 25 Hz a car
braking at 2 g moves its position's second difference by 0.03 m. Velocities and the yaw rate follow
the inputs step by step, where a genuine jump looks like a glitch, so they are left as recorded."""


def spikes(values: np.ndarray, time_ns: np.ndarray, threshold: float, floor: float) -> np.ndarray:
    """Where ``values`` has a one-sample spike: |d_i| over ``threshold`` robust standard deviations of
    d (1.4826 × its median absolute deviation) and over ``floor``, the largest of its neighbours', and
    its samples evenly spaced (a sample next to a dropout is no spike)."""
    flagged = np.zeros(len(values), bool)
    if len(values) < 3:
        return flagged
    gaps = np.diff(time_ns)
    even = np.abs(gaps[1:] - gaps[:-1]) <= 0.25 * np.median(gaps)
    d = np.abs(values[:-2] - 2 * values[1:-1] + values[2:])
    sigma = 1.4826 * np.median(np.abs(d - np.median(d)))
    big = d > max(threshold * sigma, floor)
    left = np.r_[0.0, d[:-1]]
    right = np.r_[d[1:], 0.0]
    flagged[1:-1] = big & even & (d >= left) & (d >= right)
    return flagged


def repair_outliers(signals: dict[str, Series], threshold: float) -> tuple[dict[str, Series], dict[str, int]]:
    """The state signals with each spike sample replaced by its neighbours' mean (the heading unwrapped
    first, and wrapped back); and how many samples were replaced, per signal."""
    repaired, counts = dict(signals), {}
    for name, floor in FLOORS.items():
        if name not in signals:
            continue
        series = signals[name]
        values = np.unwrap(series.values) if name == "heading" else series.values.astype(float)
        flagged = spikes(values, series.time_ns, threshold, floor)
        if not flagged.any():
            continue
        fixed = values.copy()
        index = np.flatnonzero(flagged)
        fixed[index] = 0.5 * (values[index - 1] + values[index + 1])
        if name == "heading":
            fixed = np.mod(fixed + np.pi, 2 * np.pi) - np.pi
        repaired[name] = dataclasses.replace(series, values=fixed)
        counts[name] = len(index)
    return repaired, counts
