"""A recording's signals as time series in SI units: what every source reader returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from collectors.recorded.mapping import GEODETIC, KIND, UNITS, Signal
from lfbl_data.errors import LfblError


class SourceError(LfblError, ValueError):
    """A source file that cannot be read as the mapping says."""


@dataclass
class Series:
    """One signal: times [ns since the source's epoch] and values in SI units (heading: radians)."""

    time_ns: np.ndarray
    values: np.ndarray
    out_of_order: int = 0
    """samples the source held after a later time stamp (sorted into place)"""
    repeated: int = 0
    """samples whose time stamp an earlier one had (the last of each was kept)"""
    infinite: int = 0
    """samples whose value was ±inf (dropped, as an empty cell is)"""


@dataclass
class RawTopic:
    """Source values as recorded, for the imported log's ``/lfbl/raw/...`` topics."""

    name: str
    """the source's topic (a bag's ``/odom``) or ``csv``"""
    time_ns: np.ndarray
    values: dict[str, np.ndarray]
    """field path (or CSV column) → values; a quaternion field has four columns"""


@dataclass
class Recording:
    signals: dict[str, Series]
    raw: list[RawTopic]
    warnings: list[str] = field(default_factory=list)
    """what reading the source found (an imported log cut short)"""


def to_si(name: str, signal: Signal, values: np.ndarray) -> np.ndarray:
    """Values of quantity ``name`` in SI units (through the unit, then ``scale`` and ``offset``)."""
    if signal.unit == "quaternion":
        x, y, z, w = values.T
        return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    if signal.unit in GEODETIC.values():  # degrees, projected to metres once both are read
        return values
    return values * UNITS[KIND[name]][signal.unit] * signal.scale + signal.offset


def sorted_series(time_ns: np.ndarray, values: np.ndarray) -> Series:
    """Samples in time order, repeated time stamps merged to the last one, non-finite values dropped."""
    finite = np.isfinite(values).reshape(len(values), -1).all(axis=1)
    infinite = int(np.isinf(values).reshape(len(values), -1).any(axis=1).sum())
    time_ns, values = time_ns[finite], values[finite]
    out_of_order = int(np.sum(time_ns[1:] < np.maximum.accumulate(time_ns)[:-1]))
    order = np.argsort(time_ns, kind="stable")
    time_ns, values = time_ns[order], values[order]
    last = np.append(time_ns[1:] != time_ns[:-1], True)[: len(time_ns)]  # none: no sample left
    return Series(time_ns[last], values[last], out_of_order, int(len(last) - last.sum()), infinite)


def clock_from_zero(recording: Recording) -> int:
    """Shift every time of ``recording`` (in place) so that none is negative, as MCAP's unsigned log
    times need (a CSV's time may count from an event); returns the shift [ns] (0: none needed)."""
    times = [s.time_ns for s in recording.signals.values()] + [r.time_ns for r in recording.raw]
    earliest = min((int(t.min()) for t in times if len(t)), default=0)
    if earliest >= 0:
        return 0
    for series in recording.signals.values():
        series.time_ns = series.time_ns - earliest
    for raw in recording.raw:
        raw.time_ns = raw.time_ns - earliest
    return -earliest
