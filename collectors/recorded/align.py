"""Put a recording's signals on one time grid and cut it into episodes.

Each signal is resampled onto the grid t_k = t_0 + k/rate (linear interpolation, or the last sample
for commands: the zero-order hold the plant sees); a grid time where some signal's samples are stale
(further apart, or older, than ``max_staleness``) has no value. Episodes are the runs of grid times
where every signal has a value and the car moves (speed ≥ ``min_speed``), split at ``max_duration``;
runs shorter than ``min_duration`` are dropped. Every grid time lost is counted with its reason.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import savgol_filter

from collectors.recorded.mapping import COMMANDS, ImportMap
from collectors.recorded.series import Series, SourceError

NS = 1_000_000_000


@dataclass
class Grid:
    """The signals on the grid: times [ns], values per quantity, and where all of them are fresh."""

    time_ns: np.ndarray
    values: dict[str, np.ndarray]
    fresh: np.ndarray
    stale: dict[str, int] = field(default_factory=dict)
    """grid times each signal had no fresh sample for"""
    gaps: list[tuple[int, int]] = field(default_factory=list)
    """[start, end) [ns] of each gap between recordings the grid leaves out"""


def resample(
    series: Series, time_ns: np.ndarray, how: str, staleness_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """``series`` at ``time_ns`` (linear or previous), and where its samples are fresh enough."""
    t, values = series.time_ns, series.values
    after = np.searchsorted(t, time_ns, side="right")
    before = after - 1
    has_before = before >= 0
    prev = np.clip(before, 0, len(t) - 1)
    if how == "previous":
        fresh = has_before & (time_ns - t[prev] <= staleness_ns)
        return values[prev], fresh
    nxt = np.clip(after, 0, len(t) - 1)
    exact = has_before & (t[prev] == time_ns)
    bracketed = has_before & (after < len(t)) & (t[nxt] - t[prev] <= staleness_ns)
    span = np.maximum(t[nxt] - t[prev], 1)
    weight = np.where(exact, 0.0, (time_ns - t[prev]) / span)
    return values[prev] + weight * (values[nxt] - values[prev]), exact | bracketed


GAP_S = 60.0
"""A stretch longer than this [s] (and than 10 × align.max_staleness) where some signal has no sample
is a gap between recordings: the grid leaves it out instead of spanning it (two drives months apart
in one file would otherwise fill the memory with stale grid times)."""


def _covered(signals: dict[str, Series], start: int, end: int, gap_ns: int) -> list[tuple[int, int]]:
    """[start, end] less every stretch over ``gap_ns`` between two samples of some signal."""
    holes = []
    for series in signals.values():
        wide = np.flatnonzero(np.diff(series.time_ns) > gap_ns)
        holes += [(int(series.time_ns[i]), int(series.time_ns[i + 1])) for i in wide]
    pieces, at = [], start
    for a, b in sorted(holes):
        if a > at:
            pieces.append((at, min(a, end)))
        at = max(at, b)
    if at < end:
        pieces.append((at, end))
    return [(a, b) for a, b in pieces if b > a]


def to_grid(signals: dict[str, Series], mapping: ImportMap) -> Grid:
    """Every signal resampled onto one grid spanning the time all of them cover, less the gaps
    between recordings (``GAP_S``); the first grid time after a gap is stale, so no episode spans it.

    Raises:
        SourceError: the signals do not overlap in time.
    """
    start = max(int(s.time_ns[0]) for s in signals.values())
    end = min(int(s.time_ns[-1]) for s in signals.values())
    if end <= start:
        spans = ", ".join(
            f"{n} {s.time_ns[0] / NS:.3f}–{s.time_ns[-1] / NS:.3f} s" for n, s in signals.items()
        )
        raise SourceError(
            f"the mapped signals never overlap in time ({spans}): check time.stamp and the topics"
        )
    gap_ns = round(max(GAP_S, 10 * mapping.align.max_staleness) * NS)
    pieces = _covered(signals, start, end, gap_ns)
    step = NS / mapping.align.rate
    times = [a + np.round(np.arange(int((b - a) // step) + 1) * step).astype(np.int64) for a, b in pieces]
    time_ns = np.concatenate(times)
    staleness_ns = round(mapping.align.max_staleness * NS)
    values, fresh, stale = {}, np.ones(len(time_ns), bool), {}
    fresh[np.cumsum([len(t) for t in times[:-1]], dtype=np.int64)] = False  # no episode across a gap
    for name, series in signals.items():
        how = mapping.align.commands if name in COMMANDS else mapping.align.states
        s = Series(series.time_ns, np.unwrap(series.values)) if name == "heading" else series
        values[name], ok = resample(s, time_ns, how, staleness_ns)
        stale[name] = int((~ok).sum())
        fresh &= ok
    gaps = [(b, a) for (_, b), (a, _) in itertools.pairwise(pieces)]
    return Grid(time_ns, values, fresh, stale, gaps)


def derive_velocities(grid: Grid, frame: str, rate: float) -> None:
    """Where the mapping names no velocity: add the positions' rate of change (central differences)
    to ``grid`` as velocity_x, velocity_y in the mapping's ``frame``; a grid time next to a stale one
    has no derivative, so it is marked stale too."""
    if "velocity_x" in grid.values:
        return
    dt = 1.0 / rate
    vx, vy = (np.gradient(grid.values[name], dt) for name in ("position_x", "position_y"))
    if frame == "body":
        c, s = np.cos(grid.values["heading"]), np.sin(grid.values["heading"])
        vx, vy = c * vx + s * vy, -s * vx + c * vy
    grid.values["velocity_x"], grid.values["velocity_y"] = vx, vy
    grid.fresh = grid.fresh & np.roll(grid.fresh, 1) & np.roll(grid.fresh, -1)
    grid.fresh[[0, -1]] = False


@dataclass
class Cut:
    """Episodes as (first, last) grid indices, inclusive: last − first steps each (the last grid
    time holds the state after the episode's last step), and grid times lost, by reason."""

    episodes: list[tuple[int, int]]
    lost: dict[str, int]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1, strict=True))


def cut_episodes(grid: Grid, speed: np.ndarray, mapping: ImportMap) -> Cut:
    """Episodes where every signal is fresh and the car moves (see the module docstring)."""
    rate, rules = mapping.align.rate, mapping.episodes
    moving = np.abs(speed) >= rules.min_speed
    lost = {"stale": int((~grid.fresh).sum()), "standing": int((grid.fresh & ~moving).sum()), "short": 0}
    min_steps = max(1, round(rules.min_duration * rate))
    most = round(rules.max_duration * rate) if rules.max_duration > 0 else None
    episodes = []
    for first, last in _runs(grid.fresh & moving):
        if last - first < min_steps:
            lost["short"] += last - first + 1
            continue
        while most is not None and last - first > most:
            episodes.append((first, first + most))
            first += most
        if last - first >= min_steps:
            episodes.append((first, last))
        else:
            lost["short"] += last - first
    return Cut(episodes, lost)


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """A Savitzky–Golay filter (order 2) of one episode's values; unchanged for window 0 or an episode
    shorter than the window."""
    if window == 0 or len(values) < window:
        return values
    return savgol_filter(values, window, 2, mode="interp")


def derivative(values: np.ndarray, dt: float) -> np.ndarray:
    """d/dt of one episode's values by central differences (one-sided at the ends)."""
    if len(values) < 2:
        raise SourceError("an episode of one grid time has no derivative")
    return np.gradient(values, dt)
