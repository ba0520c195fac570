"""Least-squares LFBL: fit Δβ(x) = W_β φ(x), Δα(x) = W_α φ(x) from a log in one linear solve.

The plant's own linearizing law maps a wanted output acceleration to the input that produces it,
u = β_p(x) + α_p(x) a. Each logged step shows one such pair: the applied input u_k and the
acceleration ã_k it produced, read from H_k = ξ_{k+1} − Ā ξ_k in one of two ways (``target``):

- ``discrete``: ã_k = B̄⁺ H_k, per axis the least-squares a with B̄ a ≈ H_k. The fitted controller
  then makes the plant's *step* answer like the discrete reference, zero-order hold included, so its
  discrete LFBL loss can go below the continuous-time oracle's.
- ``continuous``: per axis, solve H_k = (Δt²/2, Δt)·a + (Δt³/6, Δt²/2)·j for the acceleration a and
  jerk j at the step's start (a linear ÿ over the step); a = 6 h_p/Δt² − 2 h_v/Δt. The fit then
  converges to the plant's continuous-time law, i.e. to the exact correction (the oracle).

With β_p = β_m + Δβ and α_p = α_m + Δα, the residual

    u_k − β_m(x_k) − α_m(x_k) ã_k = W_β φ(x_k) + W_α φ(x_k) ã_k

is linear in the unknown weights: one least-squares problem per input channel over the columns
[φ, φ·ã_1, φ·ã_2]. Steps with the speed guard on are left out (there the model's α_m is not A⁻¹).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
import polars as pl

from collectors.control.controller import ControllerConfig, nominal_terms
from collectors.control.corrections import LinearStructuredCorrection
from collectors.control.features import FEATURES, STRUCTURED_FEATURES, correction_state, features
from collectors.plants.bicycle import BicycleParams
from lfbl_data.config import Domain
from lfbl_data.errors import LfblError
from lfbl_data.linear import discrete_reference, next_xi, scaled_lstsq, xi
from lfbl_data.schema import columns


@dataclass(frozen=True)
class LstsqConfig:
    """``lfbl-learn lstsq``: the feature set and the held-out split."""

    features: Annotated[tuple[str, ...], Domain(min_length=1, unique=True)] = STRUCTURED_FEATURES
    """names of the features φ(x) both Δβ and Δα are linear in (see collectors/control/corrections.py)"""
    ridge: Annotated[float, Domain(ge=0, le=1e12)] = 0.0
    """Tikhonov weight λ on ‖W‖² (0: plain least squares)"""
    target: Literal["auto", "discrete", "continuous"] = "auto"
    """what ã_k is fitted to: the discrete step (beats the oracle's loss; robust to measurement noise)
    or the plant's continuous-time law (recovers the exact correction from noise-free states); auto:
    continuous on the simulated bicycle, discrete on CarRacing and recorded cars"""
    holdout: Annotated[float, Domain(gt=0, lt=1)] = 0.2
    """fraction of episodes held out for evaluation"""
    split_seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """seed of the held-out split of the log's episodes, apart from ``seed`` so that every learner of a
    run (any seed) is scored on the same held-out episodes; change it to see another split"""
    seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """the run's seed, recorded (least squares draws no random numbers; a sweep sets it per trial)"""

    def __post_init__(self) -> None:
        if unknown := [name for name in self.features if name not in FEATURES]:
            raise ValueError(f"unknown feature(s) {unknown}; the features are {sorted(FEATURES)}")


def achieved_acceleration(
    steps: pl.DataFrame, episodes: pl.DataFrame, dt: float, target: str = "discrete"
) -> np.ndarray:
    """ã_k per axis from H_k (see the module docstring), shape (rows, 2); NaN where ξ_{k+1} is unknown."""
    a_bar, b_bar = discrete_reference(dt)
    h = next_xi(steps, episodes) - xi(steps) @ a_bar.T
    position, velocity = h[:, [0, 2]], h[:, [1, 3]]
    if target in ("continuous", "auto"):  # auto: lfbl-learn resolves it by the log's plant first
        return 6.0 * position / dt**2 - 2.0 * velocity / dt
    axis_b = b_bar[:2, 0]
    return (position * axis_b[0] + velocity * axis_b[1]) / (axis_b @ axis_b)


class LstsqProblem:
    """The least-squares problem of a log, added to a frame of steps at a time, so a log larger than
    memory is fitted a file at a time with the same weights as in one piece.

    Each :meth:`add` folds its rows into the triangular factor R of [design | target] (a streaming QR:
    R of [R; D_k | T_k]), which holds everything the solve needs: DᵀD = RᵀR, Dᵀt and the residual.
    Solving from R on unit-norm columns is the same problem :func:`~lfbl_data.linear.scaled_lstsq`
    solves on the whole design, with the accuracy of a QR, not the squared condition of the normal
    equations.
    """

    def __init__(
        self, model: BicycleParams, dt: float, config: LstsqConfig, controller: ControllerConfig | None = None
    ) -> None:
        self.model, self.dt, self.config = model, dt, config
        self.controller = controller or ControllerConfig()
        self.rows = 0
        self.weights: np.ndarray | None = None
        self.factor = np.zeros((0, 3 * len(config.features) + 2))

    def rows_of(self, steps: pl.DataFrame, episodes: pl.DataFrame) -> tuple[np.ndarray, ...]:
        """(correction states, the model's gains α_m, design, target) of the usable rows of ``steps``
        (speed guard off, a successor in the log)."""
        accel = achieved_acceleration(steps, episodes, self.dt, self.config.target)
        usable = np.isfinite(accel).all(axis=1) & ~steps["speed_guard"].to_numpy()
        x = correction_state(steps)[usable]
        u = steps.select(columns("u")).to_numpy()[usable]
        accel = accel[usable]
        offset, gain, _ = nominal_terms(x, self.model, self.controller.speed_floor)
        target = u - offset - np.einsum("nij,nj->ni", gain, accel)
        phi = features(self.config.features, x)
        return x, gain, np.hstack([phi, phi * accel[:, :1], phi * accel[:, 1:]]), target

    def add(self, steps: pl.DataFrame, episodes: pl.DataFrame) -> tuple[np.ndarray, ...]:
        """Fold the usable rows of ``steps`` (whole episodes) into the factor; returns those rows
        (:meth:`rows_of`), which :meth:`FitStatistics.add_rows` takes once the problem is solved."""
        rows = _, _, design, target = self.rows_of(steps, episodes)
        self.rows += len(design)
        stacked = np.vstack([self.factor, np.hstack([design, target])])
        self.factor = np.linalg.qr(stacked, mode="r") if len(stacked) else self.factor
        return rows

    def solve(self) -> LinearStructuredCorrection:
        """The fitted correction.

        Raises:
            LfblError: fewer usable rows than unknowns.
        """
        f = len(self.config.features)
        if self.rows < 3 * f:
            raise LfblError(
                f"the log has only {self.rows} usable steps for {3 * f} unknowns per channel: "
                "collect more (or longer) episodes, or fit fewer features"
            )
        r_design, r_target = self.factor[: 3 * f, : 3 * f], self.factor[: 3 * f, 3 * f :]
        self.weights = weights = scaled_lstsq(r_design, r_target, self.config.ridge)  # (3F, 2): channels
        w_offset = weights[:f].T  # (2, F)
        w_gain = np.stack([weights[f : 2 * f].T, weights[2 * f :].T], axis=1)  # (2 rows i, 2 cols j, F)
        return LinearStructuredCorrection(tuple(self.config.features), w_offset, w_gain)


class FitStatistics:
    """The residual and the determinant ratio of a solved problem's correction over its training
    steps, added a frame at a time (the median ratio of every ``stride``-th row: exact at stride 1)."""

    def __init__(
        self, problem: LstsqProblem, correction: LinearStructuredCorrection, stride: int = 1
    ) -> None:
        self.problem, self.correction, self.stride = problem, correction, stride
        self.squares, self.count, self.ratios = 0.0, 0, []

    def add(self, steps: pl.DataFrame, episodes: pl.DataFrame) -> None:
        self.add_rows(self.problem.rows_of(steps, episodes))

    def add_rows(self, rows: tuple[np.ndarray, ...]) -> None:
        """Add the rows :meth:`LstsqProblem.rows_of` gave."""
        x, gain, design, target = rows
        residual = target - design @ self.problem.weights
        self.squares += float(np.sum(residual**2))
        self.count += residual.size
        ratio = np.abs(np.linalg.det(gain + self.correction(x)[1]) / np.linalg.det(gain))
        self.ratios.append(ratio[:: self.stride])

    def as_dict(self) -> dict:
        ratio = np.concatenate(self.ratios) if self.ratios else np.array([np.nan])
        return {
            "residual_rms": float(np.sqrt(self.squares / max(self.count, 1))),
            "min_det_ratio": float(ratio.min()),
            "median_det_ratio": float(np.median(ratio)),
        }


def fit_lstsq(
    steps: pl.DataFrame,
    episodes: pl.DataFrame,
    model: BicycleParams,
    dt: float,
    config: LstsqConfig,
    controller: ControllerConfig | None = None,
) -> tuple[LinearStructuredCorrection, dict]:
    """Fit the correction on ``steps``; returns it and fit statistics (rows used, seconds, residual)."""
    began = time.perf_counter()
    problem = LstsqProblem(model, dt, config, controller)
    rows = problem.add(steps, episodes)
    correction = problem.solve()
    stats = FitStatistics(problem, correction)
    stats.add_rows(rows)
    return correction, {"rows": problem.rows, "fit_seconds": time.perf_counter() - began, **stats.as_dict()}
