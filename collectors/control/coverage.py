"""The box of states and virtual inputs a correction was fitted on, and corrections held to it."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from collectors.control.features import CorrectionFileError, correction_state
from lfbl_data.schema import columns

HEADING_FREE_FROM = 3
"""The first column of a correction state that :class:`Coverage` bounds: V, β and what follows (the
lag state, a recorded car's measured signals); position and heading are not bounded (a correction
must hold in every direction and place)."""


@dataclass(frozen=True)
class Coverage:
    """The box of states and virtual inputs a correction was fitted on: per heading-free column of the
    correction state (V, β, the lag state or measured signals; NaN where the log had none) and per
    virtual input, the ``quantile`` and 1 − ``quantile`` of the training steps. A covered correction
    is evaluated at the state clamped into that box, so beyond its data it keeps the value it has at
    the data's edge instead of extrapolating: a trust region for flexible corrections fitted on thin
    data. Opt-in (``correction_coverage``): a correction exact in its features (the bicycle's) extrapolates
    correctly, and on CarRacing the stack drives inside its logs' box (97 % of the steps: the spins of
    the direct correction were not extrapolation; docs/experiments/know-before-you-drive.md)."""

    low: np.ndarray
    high: np.ndarray
    v_low: np.ndarray
    v_high: np.ndarray
    quantile: float = 0.0

    @classmethod
    def of(cls, x: np.ndarray, v: np.ndarray, quantile: float) -> Coverage:
        """The box of correction states ``x`` (rows, columns) and virtual inputs ``v`` (rows, 2)."""
        part = x[:, HEADING_FREE_FROM:]
        with warnings.catch_warnings():  # an all-NaN column (no lag state there) stays NaN: unbounded
            warnings.simplefilter("ignore", RuntimeWarning)
            low, high = np.nanquantile(part, [quantile, 1.0 - quantile], axis=0)
        v_low, v_high = np.nanquantile(v, [quantile, 1.0 - quantile], axis=0)
        return cls(low, high, v_low, v_high, quantile)

    def state(self, x: np.ndarray) -> np.ndarray:
        """``x`` with its heading-free columns clamped into the box (NaN entries kept NaN)."""
        width = min(x.shape[-1] - HEADING_FREE_FROM, len(self.low))
        part = x[..., HEADING_FREE_FROM : HEADING_FREE_FROM + width]
        clamped = np.fmin(np.fmax(part, self.low[:width]), self.high[:width])  # NaN bound: none
        out = np.array(x, dtype=float)
        out[..., HEADING_FREE_FROM : HEADING_FREE_FROM + width] = np.where(np.isnan(part), part, clamped)
        return out

    def virtual(self, v: np.ndarray) -> np.ndarray:
        """``v`` clamped into the box of the training steps' virtual inputs."""
        return np.clip(v, self.v_low, self.v_high)

    def to_json(self) -> dict:
        def pairs(low, high):
            return [
                None if np.isnan(a) or np.isnan(b) else [float(a), float(b)]
                for a, b in zip(low, high, strict=True)
            ]

        return {
            "quantile": self.quantile,
            "state": pairs(self.low, self.high),
            "v": pairs(self.v_low, self.v_high),
        }

    @classmethod
    def from_json(cls, spec: object, path: Path) -> Coverage:
        """A ``coverage`` record, checked: lists of [low, high] pairs (null: that column unbounded)."""

        def bounds(key: str, length: int | None) -> tuple[np.ndarray, np.ndarray]:
            rows = spec.get(key) if isinstance(spec, dict) else None
            ok = isinstance(rows, list) and (length is None or len(rows) == length)
            ok = ok and all(r is None or (isinstance(r, list) and len(r) == 2) for r in rows)
            if not ok:
                raise CorrectionFileError(
                    f"'{path}': 'coverage.{key}' must be a list of [low, high] pairs (or null); refit the "
                    "correction with lfbl-learn"
                )
            pairs = np.array([[np.nan, np.nan] if r is None else r for r in rows], dtype=float)
            finite = np.isfinite(pairs).all(axis=1) | np.isnan(pairs).all(axis=1)
            if not finite.all() or (pairs[:, 0] > pairs[:, 1]).any():
                raise CorrectionFileError(f"'{path}': 'coverage.{key}' holds a pair that is not low ≤ high")
            return pairs[:, 0], pairs[:, 1]

        low, high = bounds("state", None)
        v_low, v_high = bounds("v", 2)
        return cls(low, high, v_low, v_high, float(spec.get("quantile", 0.0)))


COVERAGE_QUANTILE = 0.001
"""The share of training steps a :class:`Coverage` leaves outside each bound (a few glitch steps do
not widen the box)."""


def data_coverage(steps: pl.DataFrame, quantile: float = COVERAGE_QUANTILE) -> Coverage:
    """The :class:`Coverage` of logged ``steps`` (a learner's training steps)."""
    return Coverage.of(correction_state(steps), steps.select(columns("v")).to_numpy(), quantile)


class CoveredStructured:
    """A structured correction evaluated at the state clamped into its :class:`Coverage`."""

    def __init__(self, correction, coverage: Coverage) -> None:
        self.correction, self.coverage = correction, coverage
        self.names = getattr(correction, "names", ())

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.correction(self.coverage.state(x))


class CoveredResidual:
    """A residual correction evaluated at the state and virtual input clamped into its coverage."""

    def __init__(self, correction, coverage: Coverage) -> None:
        self.correction, self.coverage = correction, coverage
        self.names = getattr(correction, "names", ())

    def __call__(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return self.correction(self.coverage.state(x), self.coverage.virtual(v))
