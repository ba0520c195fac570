"""The named features a learned correction reads, and the correction state a log gives them.

A correction's features are written by name, so a file says exactly what its coefficients multiply.
The state the features see is the model's five numbers (x, y, ψ, V, β) followed, on CarRacing, by the
actuators' lag (:data:`collectors.plants.carracing.LAG_STATE`) and, on an imported log, by the car's
measured signals (``/lfbl/measured``): :func:`correction_state` reads that state back from a log, so a
correction may use ``prev_gas``, ``wheel_angle_lag``, ``yaw_rate`` and the like.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import polars as pl

from collectors.control.controller import (
    ControllerConfig,
    guarded_speed,
)
from collectors.plants.bicycle import steering_angle
from collectors.plants.carracing import CARRACING_MODEL, LAG_STATE, rear_rim_speed
from lfbl_data.errors import LfblError
from lfbl_data.linear import next_values
from lfbl_data.schema import MEASURED_GROUPS, columns

SPEED_FLOOR = ControllerConfig().speed_floor
MEASURED = MEASURED_GROUPS["measured"]
"""A recorded car's measured signals, in the order the correction state holds them."""


class CorrectionFileError(LfblError):
    """A ``--controller`` file that is not a correction lfbl-learn wrote."""


def _theta(x: np.ndarray) -> np.ndarray:
    return x[..., 2] + x[..., 4]


def _inverse_speed(x: np.ndarray) -> np.ndarray:
    return 1.0 / guarded_speed(x[..., 3], SPEED_FLOOR)[0]


LAG_START = 5
"""the column of the lag state in a state the features see (after the model's x)"""


def _slot(x: np.ndarray, start: int, names: tuple[str, ...], name: str, where: str) -> np.ndarray:
    """Column ``name`` of the block ``names`` that starts at column ``start`` of a correction state."""
    if x.shape[-1] < start + len(names):
        raise CorrectionFileError(f"feature '{name}' {where}: use the model-state features on other plants")
    return x[..., start + names.index(name)]


def _lag(x: np.ndarray, name: str) -> np.ndarray:
    state = ", ".join(LAG_STATE)
    where = f"needs CarRacing's lag state ({state}), which only the CarRacing stack and its logs give"
    return _slot(x, LAG_START, LAG_STATE, name, where)


MEASURED_START = LAG_START + len(LAG_STATE)
"""the column of a recorded car's measured signals in a state the features see (after the lag slots,
which are NaN on such a log)"""


def _measured(x: np.ndarray, name: str) -> np.ndarray:
    where = "is a signal a recorded car measured, which only an imported log gives (lfbl-import)"
    return _slot(x, MEASURED_START, MEASURED, name, where)


def _wheel_angle_lag(x: np.ndarray) -> np.ndarray:
    """The front wheels' joint angle minus the angle the commanded slip β asks for."""
    return _lag(x, "wheel_angle") - steering_angle(x[..., 4], CARRACING_MODEL)


FEATURES: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "one": lambda x, v: np.ones(x.shape[:-1]),
    "V": lambda x, v: x[..., 3],
    "V_sin_beta": lambda x, v: x[..., 3] * np.sin(x[..., 4]),
    "V2_sin_beta": lambda x, v: x[..., 3] ** 2 * np.sin(x[..., 4]),
    "sin_beta": lambda x, v: np.sin(x[..., 4]),
    "cos_beta": lambda x, v: np.cos(x[..., 4]),
    "cos_theta": lambda x, v: np.cos(_theta(x)),
    "sin_theta": lambda x, v: np.sin(_theta(x)),
    "cos_theta_over_V": lambda x, v: np.cos(_theta(x)) * _inverse_speed(x),
    "sin_theta_over_V": lambda x, v: np.sin(_theta(x)) * _inverse_speed(x),
    "v_1": lambda x, v: v[..., 0],
    "v_2": lambda x, v: v[..., 1],
    "prev_gas": lambda x, v: _lag(x, "prev_gas"),
    "prev_brake": lambda x, v: _lag(x, "prev_brake"),
    "wheel_angle_lag": lambda x, v: _wheel_angle_lag(x),
    "rear_wheel_slip": lambda x, v: _lag(x, "rear_wheel_speed") - x[..., 3],
    **{name: (lambda n: lambda x, v: _measured(x, n))(name) for name in MEASURED},
    "V_yaw_rate": lambda x, v: x[..., 3] * _measured(x, "yaw_rate"),
}
"""Features by name; ``…_over_V`` use the controller's guarded speed, so they stay finite at V = 0;
``prev_gas`` … ``rear_wheel_slip`` read CarRacing's lag state (the rear wheels' rim speed minus V is
their slip); ``yaw_rate`` … ``wheel_rr`` (:data:`MEASURED`) and ``V_yaw_rate`` a recorded car's
measured signals."""

MEASURED_FEATURES = (*MEASURED, "V_yaw_rate")
"""Features only an imported log has."""

LAG_FEATURES = ("prev_gas", "prev_brake", "wheel_angle_lag", "rear_wheel_slip")
"""CarRacing's actuator lag as features."""

FEEDBACK_MEASURED = ("prev_accel", "prev_slip_rate", "steering", "beta_steering", "accel_x")
"""A recorded car's measured signals that are its own commands, or that its last command sets within a
step: the previous step's inputs, the commanded steering angle and its kinematic slip, and the IMU's
longitudinal acceleration, the car's answer to the last acceleration command (on the tyre car a direct
law on it alternated its commands every 20 ms step and lost the car; without it, it drove smoothly:
docs/experiments/tyres.md)."""
FEEDBACK_FEATURES = (*LAG_FEATURES, *FEEDBACK_MEASURED)
"""Features of the actuators' state, which the law's own recent commands set: a correction on them
feeds back on its own output in closed loop, a loop that a log recorded under another law never
shows (on CarRacing a direct correction on the lag features cut the one-step loss 48 % and spun
the car; without them 12 %, and it drove as the nominal)."""


FEEDBACK_COLUMNS = (
    *range(LAG_START, LAG_START + len(LAG_STATE)),
    *(MEASURED_START + MEASURED.index(n) for n in FEEDBACK_MEASURED),
)
"""The columns of a correction state that hold the actuators' state (what FEEDBACK_FEATURES read)."""


def feedback_features(law) -> list[str]:
    """The :data:`FEEDBACK_FEATURES` a controller's correction, a loaded correction or any member of
    an ensemble reads (the first part found that reads any)."""
    parts = [law]
    while parts:
        part = parts.pop()
        parts += getattr(part, "members", [])
        parts += [p for a in ("correction", "residual") if (p := getattr(part, a, None)) is not None]
        names = getattr(part, "names", ())
        if used := [n for n in FEEDBACK_FEATURES if n in names]:
            return used
    return []


COMMANDS = ("gas", "brake", "steer")
"""CarRacing's logged command, in the order the lag state holds its previous value"""
REAR_RIM_SPEED = rear_rim_speed(pl.col("extra.omega_rl"), pl.col("extra.omega_rr"))
"""the rear wheels' rim speed from a log's wheel speeds (as :func:`collectors.plants.carracing.lag_state`)"""


def has_lag_state(steps: pl.DataFrame) -> bool:
    """Whether the steps carry CarRacing's actuator readings (other plants' logs hold them as nulls)."""
    column = "extra.steer_angle"
    return column in steps.columns and steps[column].null_count() < steps.height


def has_measured(steps: pl.DataFrame) -> bool:
    """Whether the steps carry a recorded car's measured signals (an imported log's)."""
    column = "measured.yaw_rate"
    return column in steps.columns and steps[column].null_count() < steps.height


def _measured_columns(steps: pl.DataFrame, shift: int = 0) -> np.ndarray:
    """The measured group per row (NaN where the source had no such signal), ``shift`` rows later
    within each episode (the last row's values after its end)."""
    values = [pl.col(f"measured.{n}").cast(pl.Float64) for n in MEASURED]
    if shift:
        values = [v.shift(-shift).over("episode").fill_null(v) for v in values]
    return steps.select(values).fill_null(float("nan")).to_numpy()


def correction_state(steps: pl.DataFrame) -> np.ndarray:
    """Per logged step, the state a correction sees: the model's x, and on a CarRacing log its lag
    state after it (the previous step's command, 0 at an episode's start; the wheels' joint angle and
    rear rim speed as logged); on an imported log the lag slots are NaN and the measured signals
    follow (:data:`MEASURED_START`)."""
    x = steps.select(columns("x")).to_numpy()
    if has_measured(steps):
        return np.hstack([x, np.full((len(x), len(LAG_STATE)), np.nan), _measured_columns(steps)])
    if not has_lag_state(steps):
        return x
    previous = [pl.col(f"command.{c}").shift(1).over("episode").fill_null(0.0) for c in COMMANDS]
    lag = steps.select(*previous, pl.col("extra.steer_angle"), REAR_RIM_SPEED).to_numpy()
    return np.hstack([x, lag])


def next_correction_state(steps: pl.DataFrame, episodes: pl.DataFrame) -> np.ndarray:
    """:func:`correction_state` one step later, per row (NaN where the log has no next state); after
    an episode's last step the lag's wheel readings are the last step's (the log ends there)."""
    x_next = next_values(steps, episodes, columns("x"))
    if has_measured(steps):
        lag = np.full((len(x_next), len(LAG_STATE)), np.nan)
        return np.hstack([x_next, lag, _measured_columns(steps, shift=1)])
    if not has_lag_state(steps):
        return x_next
    later = [pl.col("extra.steer_angle"), REAR_RIM_SPEED]
    lag = steps.select(
        *(pl.col(f"command.{c}") for c in COMMANDS),
        *(value.shift(-1).over("episode").fill_null(value) for value in later),
    ).to_numpy()
    return np.hstack([x_next, lag])


STRUCTURED_FEATURES = (
    "one",
    "V",
    "V_sin_beta",
    "cos_theta",
    "sin_theta",
    "cos_theta_over_V",
    "sin_theta_over_V",
)
"""Spans β_p − β_m and α_p − α_m exactly for bicycles that differ in l_r, input gains and drag:
β = (c_d V / k_a, −(V/l_r) sin β / k_b) and α = [[cos θ, sin θ]/k_a, [−sin θ, cos θ]/(k_b V)]."""

RESIDUAL_FEATURES = ("V", "sin_beta", "cos_beta", "cos_theta", "sin_theta", "v_1", "v_2")
"""Observation of the residual framing: enough to express Δu = Δβ(x) + Δα(x) v."""


def features(names: tuple[str, ...] | list[str], x: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
    """φ(x, v) stacked on the last axis, shape (..., len(names))."""
    unknown = [n for n in names if n not in FEATURES]
    if unknown:
        raise CorrectionFileError(f"unknown feature(s) {unknown}; known: {sorted(FEATURES)}")
    v = np.zeros((*x.shape[:-1], 2)) if v is None else v
    return np.stack([np.broadcast_to(FEATURES[n](x, v), x.shape[:-1]) for n in names], axis=-1)
