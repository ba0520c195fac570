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
    controller = controller or ControllerConfig()
    accel = achieved_acceleration(steps, episodes, dt, config.target)
    usable = np.isfinite(accel).all(axis=1) & ~steps["speed_guard"].to_numpy()
    x = correction_state(steps)[usable]
    u = steps.select(columns("u")).to_numpy()[usable]
    accel = accel[usable]
    if len(x) < 3 * len(config.features):
        raise LfblError(
            f"the log has only {len(x)} usable steps for {3 * len(config.features)} unknowns per channel: "
            "collect more (or longer) episodes, or fit fewer features"
        )
    offset, gain, _ = nominal_terms(x, model, controller.speed_floor)
    target = u - offset - np.einsum("nij,nj->ni", gain, accel)
    phi = features(config.features, x)
    design = np.hstack([phi, phi * accel[:, :1], phi * accel[:, 1:]])
    weights = scaled_lstsq(design, target, config.ridge)  # (3F, 2): columns are input channels
    f = len(config.features)
    w_offset = weights[:f].T  # (2, F)
    w_gain = np.stack([weights[f : 2 * f].T, weights[2 * f :].T], axis=1)  # (2 rows i, 2 cols j, F)
    residual = target - design @ weights
    correction = LinearStructuredCorrection(tuple(config.features), w_offset, w_gain)
    ratio = np.abs(np.linalg.det(gain + correction(x)[1]) / np.linalg.det(gain))
    stats = {
        "rows": len(x),
        "fit_seconds": time.perf_counter() - began,
        "residual_rms": float(np.sqrt(np.mean(residual**2))),
        "min_det_ratio": float(ratio.min()),
        "median_det_ratio": float(np.median(ratio)),
    }
    return correction, stats
