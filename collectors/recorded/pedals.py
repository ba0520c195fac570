"""A pedal map fitted on the imported log itself, for cars commanded by throttle and brake.

The kinematic model's input is an acceleration a. Where a car is commanded by pedals, the map

    a = w · (throttle, throttle·V, brake, brake·V, 1, V, V²)

is fitted by least squares to the acceleration each step achieved, (V_{k+1} − V_k)/Δt at the
reference point (the plant holds the pedals over the step), over the episodes the learners train on
(the learners' default split, :mod:`lfbl_data.splits`), and scored on the ones they hold out; the
applied u's a is the map's value for the pedals sent. It is linear in its weights, so it fits in
milliseconds and the same log gives the same map; the learners then correct what the map and the
kinematic model still get wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from collectors.recorded.series import SourceError
from lfbl_data.linear import scaled_lstsq

TERMS = ("throttle", "throttle*V", "brake", "brake*V", "1", "V", "V^2")


@dataclass(frozen=True)
class PedalMap:
    weights: np.ndarray
    rmse: float
    """the fit's residual [m/s²]"""
    r2: float
    """the fraction of dV/dt's variance the map explains, on the steps it was fitted on"""
    heldout_r2: float | None = None
    """the same on the held-out episodes' steps"""

    def __call__(self, throttle: np.ndarray, brake: np.ndarray, speed: np.ndarray) -> np.ndarray:
        return _terms(throttle, brake, speed) @ self.weights

    def to_json(self) -> dict:
        return {
            "terms": list(TERMS),
            "weights": self.weights.tolist(),
            "rmse": self.rmse,
            "r2": self.r2,
            "heldout_r2": self.heldout_r2,
        }

    def r2_on(self, throttle: np.ndarray, brake: np.ndarray, speed: np.ndarray, accel: np.ndarray) -> float:
        """The fraction of ``accel``'s variance the map explains on these steps."""
        residual = accel - self(throttle, brake, speed)
        return 1.0 - float(np.var(residual)) / (float(np.var(accel)) or 1.0)


def _terms(throttle: np.ndarray, brake: np.ndarray, speed: np.ndarray) -> np.ndarray:
    return np.stack(
        [throttle, throttle * speed, brake, brake * speed, np.ones_like(speed), speed, speed**2], axis=-1
    )


def fit_pedal_map(throttle: np.ndarray, brake: np.ndarray, speed: np.ndarray, accel: np.ndarray) -> PedalMap:
    """The least-squares map from pedals and speed to the measured acceleration.

    Raises:
        SourceError: the pedals never move, so no map can be told from the drag.
    """
    design = _terms(throttle, brake, speed)
    if np.ptp(throttle) == 0 and np.ptp(brake) == 0:
        raise SourceError(
            "the throttle and brake never change in the log's episodes, so no pedal map can be told from "
            "the drag: check that signals.throttle and signals.brake name the pedal columns, or map a "
            "commanded or measured acceleration as signals.accel instead"
        )
    weights = scaled_lstsq(design, accel)
    residual = accel - design @ weights
    variance = float(np.var(accel)) or 1.0
    return PedalMap(weights, float(np.sqrt(np.mean(residual**2))), 1.0 - float(np.var(residual)) / variance)


WEAK_R2 = 0.8
"""Below this held-out R² the import warns: the learners will be correcting the pedal map's error."""


def pedal_warnings(pedal_map: PedalMap) -> list[str]:
    """Warnings for a map that explains little of the held-out acceleration, or whose throttle slows the
    car down at every speed it was fitted at."""
    warnings = []
    r2 = pedal_map.heldout_r2
    if r2 is not None and r2 < WEAK_R2:
        warnings.append(
            f"the pedal map explains {r2:.2f} of the held-out acceleration's variance (R² under {WEAK_R2}): "
            "the learners will correct what it misses; a commanded or measured acceleration "
            "(signals.accel) is better where the log has one"
        )
    if pedal_map.weights[0] < 0 and pedal_map.weights[1] <= 0:
        warnings.append(
            "the pedal map's throttle weight is negative (more throttle, less acceleration): check the "
            "throttle signal's unit and sign"
        )
    return warnings
