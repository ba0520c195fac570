"""Learned corrections as files: named features of (x, v) and the loader behind ``--controller PATH``.

A learner writes ``correction.json``; this module turns it back into the controller's hook without
any learner code:

- ``{"kind": "structured-linear", "features": [...], "offset": [[...], [...]], "gain": [[[...]]]}``:
  Δβ(x) = W_β φ(x) (W_β: 2 × F) and Δα(x) = W_α φ(x) (W_α: 2 × 2 × F), the least-squares form;
- ``{"kind": "residual-policy", "features": [...], "policy": "policy.pt", "action_scale": [...]}``:
  Δu(x, v) = action_scale ⊙ π(φ(x, v)) with π a SAC actor's mean action, a TorchScript file or
  (``"policy": "policy.onnx"``, as ``correction-onnx.json`` names it) an ONNX file run on onnxruntime;
- ``{"kind": "structured-policy", ...}``: (Δβ, Δα) = action_scale ⊙ π(φ(x)), six numbers.

Features are written by name, so the file says exactly what the coefficients multiply. On CarRacing
the state the features see may carry the actuators' lag after the model's five numbers
(:data:`collectors.carracing.LAG_STATE`): the stack passes it, and :func:`correction_state` reads it
back from a log, so a correction may use ``prev_gas``, ``wheel_angle_lag`` and the like.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from collectors.bicycle import BicycleParams, steering_angle
from collectors.carracing import CARRACING_MODEL, LAG_STATE, rear_rim_speed
from collectors.controller import (
    ControllerConfig,
    LinearizingController,
    ResidualCorrection,
    StructuredCorrection,
    guarded_speed,
)
from lfbl_data.errors import LfblError, first_line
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

FEEDBACK_FEATURES = (*LAG_FEATURES, "prev_accel", "prev_slip_rate", "steering")
"""Features of the actuators' state, which the law's own recent commands set: a correction on them
feeds back on its own output in closed loop, a loop that a log recorded under another law never
shows (on CarRacing a direct correction on the lag features cut the one-step loss 48 % and spun
the car; without them 12 %, and it drove as the nominal)."""


FEEDBACK_COLUMNS = (
    *range(LAG_START, LAG_START + len(LAG_STATE)),
    *(MEASURED_START + MEASURED.index(n) for n in ("prev_accel", "prev_slip_rate", "steering")),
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
"""the rear wheels' rim speed from a log's wheel speeds (as :func:`collectors.carracing.lag_state`)"""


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


class LinearStructuredCorrection:
    """Δβ = W_β φ(x), Δα = W_α φ(x) (implements StructuredCorrection)."""

    def __init__(self, names: tuple[str, ...], offset: np.ndarray, gain: np.ndarray) -> None:
        self.names = tuple(names)
        self.offset = np.asarray(offset, dtype=float)  # (2, F)
        self.gain = np.asarray(gain, dtype=float)  # (2, 2, F)

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi = features(self.names, x)
        return phi @ self.offset.T, np.einsum("...f,ijf->...ij", phi, self.gain)

    def to_json(self) -> dict:
        return {
            "kind": "structured-linear",
            "features": list(self.names),
            "offset": self.offset.tolist(),
            "gain": self.gain.tolist(),
        }


class PolicyCorrection:
    """A policy π on named features, its action scaled by ``action_scale``: π maps a float32 array
    of features (rows, F) to actions (rows, A) — a TorchScript module from a file, or a learner's
    own ``predict`` while it trains."""

    def __init__(
        self, names: tuple[str, ...], policy: Callable[[np.ndarray], np.ndarray], action_scale: np.ndarray
    ) -> None:
        self.names = tuple(names)
        self.policy = policy
        self.action_scale = np.asarray(action_scale, dtype=float)

    def act(self, phi: np.ndarray) -> np.ndarray:
        action = np.asarray(self.policy(phi.reshape(-1, phi.shape[-1]).astype(np.float32)), dtype=float)
        return (action * self.action_scale).reshape(*phi.shape[:-1], -1)


class PolicyResidual(PolicyCorrection):
    """Δu = action_scale ⊙ π(φ(x, v)) (implements ResidualCorrection)."""

    def __call__(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return self.act(features(self.names, x, v))


class PolicyStructured(PolicyCorrection):
    """(Δβ, Δα) = action_scale ⊙ π(φ(x)), six numbers (implements StructuredCorrection)."""

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = self.act(features(self.names, x))
        return a[..., :2], a[..., 2:].reshape(*a.shape[:-1], 2, 2)


def load_policy(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """A policy file as a numpy function: ``.onnx`` runs on onnxruntime, anything else is TorchScript.

    Raises:
        CorrectionFileError: the file is missing or is not such a model.
    """
    if not path.is_file():
        raise CorrectionFileError(f"the correction's policy file '{path}' does not exist")
    return load_onnx(path) if path.suffix == ".onnx" else load_torchscript(path)


def load_onnx(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """An ONNX model (one float32 input) as a numpy function, on onnxruntime's CPU provider."""
    import onnxruntime

    try:
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own error kinds for a bad file
        raise CorrectionFileError(f"'{path}' is not an ONNX model ({first_line(err)})") from None
    name = session.get_inputs()[0].name

    def policy(phi: np.ndarray) -> np.ndarray:
        return session.run(None, {name: np.ascontiguousarray(phi, dtype=np.float32)})[0]

    return policy


def load_torchscript(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """A TorchScript module from ``path`` as a numpy function (only these corrections need torch).

    Raises:
        CorrectionFileError: the file is not a TorchScript module.
    """
    import torch

    try:
        with warnings.catch_warnings():  # torch.jit.load's deprecation note
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu")
    except (RuntimeError, ValueError, OSError) as err:
        raise CorrectionFileError(f"'{path}' is not a TorchScript policy ({first_line(err)})") from None

    def policy(phi: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return module(torch.as_tensor(phi)).numpy()

    return policy


POLICY_KINDS = {
    "residual-policy": PolicyResidual,
    "structured-policy": PolicyStructured,
    "residual-torchscript": PolicyResidual,  # the names before ONNX, still read
    "structured-torchscript": PolicyStructured,
}
ACTIONS = {kind: 2 if kind.startswith("residual") else 6 for kind in POLICY_KINDS}
"""How many numbers each policy kind's action has: Δu (2), or (Δβ, Δα) (2 + 4)."""


def correction_path(path: str | Path) -> Path:
    path = Path(path)
    return path / "correction.json" if path.is_dir() else path


def _array(spec: dict, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    """``spec[key]`` as a finite float array of ``shape``, or a CorrectionFileError naming it."""
    try:
        value = np.asarray(spec[key], dtype=float)
    except KeyError:
        raise CorrectionFileError(f"'{path}' has no '{key}'") from None
    except (TypeError, ValueError):
        raise CorrectionFileError(f"'{path}': '{key}' is not an array of numbers") from None
    if value.shape != shape:
        raise CorrectionFileError(f"'{path}': '{key}' has shape {value.shape}, expected {shape}")
    if not np.isfinite(value).all():
        raise CorrectionFileError(f"'{path}': '{key}' holds NaN or inf; refit the correction with lfbl-learn")
    if np.abs(value).max(initial=0.0) > MAX_WEIGHT:
        raise CorrectionFileError(
            f"'{path}': '{key}' holds {np.abs(value).max():.3g}, over {MAX_WEIGHT:g}: such a correction "
            "saturates every input; refit it (a ridge weight tames an ill-posed fit)"
        )
    return value


MAX_WEIGHT = 1e6
"""Largest magnitude a correction file may hold (fitted weights are O(1)–O(100) in SI or Box2D units)."""


def _feature_names(spec: dict, path: Path) -> tuple[str, ...]:
    names = spec.get("features")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise CorrectionFileError(f"'{path}': 'features' must be a non-empty list of feature names")
    if unknown := [n for n in names if n not in FEATURES]:
        raise CorrectionFileError(f"'{path}': unknown feature(s) {unknown}; known: {sorted(FEATURES)}")
    return tuple(names)


class EnsembleStructured:
    """The mean (Δβ, Δα) of several structured corrections (implements StructuredCorrection)."""

    def __init__(self, members: list) -> None:
        self.members = members

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        parts = [m(x) for m in self.members]
        return np.mean([p[0] for p in parts], axis=0), np.mean([p[1] for p in parts], axis=0)


class EnsembleResidual:
    """The mean Δu(x, v) of several residual corrections (implements ResidualCorrection)."""

    def __init__(self, members: list) -> None:
        self.members = members

    def __call__(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.mean([m(x, v) for m in self.members], axis=0)


class WeightedStructured:
    """w·(Δβ, Δα) of a structured correction: the law u = (1 − w)·u_nominal + w·u_learned, as
    β_m + wΔβ + (α_m + wΔα)·v is (implements StructuredCorrection)."""

    def __init__(self, correction, weight: float) -> None:
        self.correction, self.weight = correction, weight

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        delta_beta, delta_alpha = self.correction(x)
        return self.weight * delta_beta, self.weight * delta_alpha


class WeightedResidual:
    """w·Δu(x, v) of a residual correction: again u = (1 − w)·u_nominal + w·u_learned."""

    def __init__(self, correction, weight: float) -> None:
        self.correction, self.weight = correction, weight

    def __call__(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return self.weight * self.correction(x, v)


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
    the direct correction were not extrapolation; docs/experiments.md)."""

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


STRUCTURED = (
    LinearStructuredCorrection,
    PolicyStructured,
    EnsembleStructured,
    WeightedStructured,
    CoveredStructured,
)
"""The correction types that act on the controller's (Δβ, Δα) hook; the others add Δu."""


def _ensemble(spec: dict, path: Path, covered: bool) -> EnsembleStructured | EnsembleResidual:
    """An ``ensemble`` correction file: the mean of its members (paths relative to the file)."""
    members = spec.get("members")
    if not isinstance(members, list) or len(members) < 2 or not all(isinstance(m, str) for m in members):
        raise CorrectionFileError(f"'{path}': 'members' must list at least two correction files")
    return ensemble_of([path.parent / m for m in members], where=f"'{path}': ", covered=covered)


def ensemble_of(
    paths: list[Path], where: str = "", covered: bool = False
) -> EnsembleStructured | EnsembleResidual:
    """The mean of the corrections at ``paths`` (files or their folders), all of one kind, each held to
    its own coverage (with ``covered``).

    Raises:
        CorrectionFileError: a member is an ensemble itself, or the members mix kinds.
    """
    check_same_fit(paths)
    loaded = []
    for member in paths:
        correction = load_correction(member, covered)
        if isinstance(correction, EnsembleStructured | EnsembleResidual):
            raise CorrectionFileError(f"{where}member '{member}' is itself an ensemble; list its members")
        loaded.append(correction)
    structured = [isinstance(m, STRUCTURED) for m in loaded]
    if any(structured) != all(structured):
        raise CorrectionFileError(
            f"{where}the members mix structured corrections (Δβ, Δα) and residual ones (Δu): an ensemble "
            "averages one kind"
        )
    return EnsembleStructured(loaded) if structured[0] else EnsembleResidual(loaded)


def policy_probe(width: int) -> np.ndarray:
    """Feature rows a policy is checked on when loaded: zeros, and seeded draws from unit to a
    hundred times the unit spread (features are physical values: speeds, angles, their products), so
    a policy that gives NaN or inf for a part of its input range is refused on load."""
    rng = np.random.default_rng(0)
    scale = np.repeat([1.0, 10.0, 100.0], 8)[:, None]
    return np.concatenate([np.zeros((1, width)), scale * rng.standard_normal((24, width))]).astype(np.float32)


def _checked_policy(spec: dict, kind: str, names: tuple[str, ...], path: Path) -> PolicyCorrection:
    if not isinstance(spec.get("policy"), str):
        raise CorrectionFileError(f"'{path}': 'policy' must name the TorchScript file beside it")
    actions = ACTIONS[kind]
    scale = _array(spec, "action_scale", (actions,), path)
    policy = load_policy(path.parent / spec["policy"])
    try:  # a module of another model fails here, not in the middle of a rollout
        probe = np.asarray(policy(policy_probe(len(names))), dtype=float)
    except Exception as err:  # TorchScript raises its own error types for wrong inputs
        raise CorrectionFileError(
            f"'{path.parent / spec['policy']}' does not take {len(names)} features ({type(err).__name__}): "
            "it is not this correction's policy"
        ) from None
    if probe.shape != (len(policy_probe(len(names))), actions) or not np.isfinite(probe).all():
        raise CorrectionFileError(
            f"'{path.parent / spec['policy']}' maps {len(names)} features to shape {probe.shape[1:]} "
            f"(finite: {bool(np.isfinite(probe).all())}), but a {kind} needs {actions} finite numbers"
        )
    return POLICY_KINDS[kind](names, policy, scale)


def load_correction(path: str | Path, covered: bool = False) -> StructuredCorrection | ResidualCorrection:
    """Load a ``correction.json`` (or the folder holding it) written by ``lfbl-learn``, checking its
    kind, feature names, array shapes, finite values and (for a policy) what the policy computes;
    with ``covered``, a correction that records its ``coverage`` is held to it (:class:`Coverage`).

    Raises:
        FileNotFoundError: no file at ``path``.
        CorrectionFileError: the file is not a valid correction.
    """
    path = correction_path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no learned correction at '{path}': pass a correction.json from lfbl-learn")
    try:
        spec = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CorrectionFileError(f"'{path}' is not a JSON correction file ({err})") from None
    kind = spec.get("kind") if isinstance(spec, dict) else None
    if kind == "ensemble":
        return _ensemble(spec, path, covered)
    if kind == "structured-linear":
        names = _feature_names(spec, path)
        offset = _array(spec, "offset", (2, len(names)), path)
        correction = LinearStructuredCorrection(names, offset, _array(spec, "gain", (2, 2, len(names)), path))
    elif kind in POLICY_KINDS:
        correction = _checked_policy(spec, kind, _feature_names(spec, path), path)
    else:
        correction = None
    if correction is not None:
        if not covered or "coverage" not in spec:
            return correction
        coverage = Coverage.from_json(spec["coverage"], path)
        covered_kind = CoveredStructured if isinstance(correction, STRUCTURED) else CoveredResidual
        return covered_kind(correction, coverage)
    known = ["structured-linear", *POLICY_KINDS, "ensemble"]
    raise CorrectionFileError(f"'{path}' has correction kind {kind!r}; lfbl-learn writes one of {known}")


def with_correction(
    model: BicycleParams,
    config: ControllerConfig,
    correction: StructuredCorrection | ResidualCorrection | None,
) -> LinearizingController:
    """The linearizing controller of ``model`` with ``correction`` on the hook its kind uses."""
    if correction is None:
        return LinearizingController(model, config)
    if isinstance(correction, STRUCTURED):
        return LinearizingController(model, config, correction=correction)
    return LinearizingController(model, config, residual=correction)


def fit_record(plant: str, model: BicycleParams) -> dict:
    """What a correction file records of what it was fitted for (``fitted_for``): the plant kind and
    the nominal model whose law it corrects. A correction corrects one model's errors on one plant;
    used with another it adds the wrong terms."""
    return {"plant": plant, "model": dataclasses.asdict(model)}


def _records(path: Path) -> list[tuple[Path, dict]]:
    """(file, fitted_for) of a correction file, or of each member of an ensemble; files from before
    the record have none (nothing to check)."""
    path = correction_path(path)
    try:
        spec = json.loads(path.read_text())
    except (OSError, ValueError):
        return []  # load_correction names the problem
    if not isinstance(spec, dict):
        return []
    if spec.get("kind") == "ensemble" and isinstance(spec.get("members"), list):
        return [r for m in spec["members"] if isinstance(m, str) for r in _records(path.parent / m)]
    record = spec.get("fitted_for")
    return [(path, record)] if isinstance(record, dict) else []


def _model_changes(record: dict, model: BicycleParams) -> list[str]:
    fitted = record.get("model") if isinstance(record.get("model"), dict) else {}
    here = dataclasses.asdict(model)
    return [
        f"{k} {fitted.get(k)} (here {here[k]})"
        for k in here
        if not (isinstance(fitted.get(k), int | float) and math.isclose(fitted[k], here[k], rel_tol=1e-9))
    ]


def check_fit(path: str | Path, plant: str, model: BicycleParams) -> None:
    """Refuse a correction (or an ensemble member) fitted for another plant kind or nominal model.

    Raises:
        CorrectionFileError: naming what differs and what to do.
    """
    for file, record in _records(Path(path)):
        if record.get("plant") != plant:
            raise CorrectionFileError(
                f"the correction '{file}' was fitted on a {record.get('plant')} log, and this is the {plant} "
                f"plant: it corrects another plant's errors; learn one from a {plant} log"
            )
        if changes := _model_changes(record, model):
            raise CorrectionFileError(
                f"the correction '{file}' was fitted for another nominal model ({', '.join(changes)}): it "
                "corrects that model's errors, not this one's; use the model it was fitted for (--set "
                "model.KEY=VALUE), or learn a correction from a log recorded with this model"
            )


def check_same_fit(paths: list[Path]) -> None:
    """Refuse ensemble members fitted for different plants or nominal models (their mean corrects
    none of them)."""
    records = [r for p in paths for r in _records(p)]
    for file, record in records[1:]:
        first, base = records[0]
        try:
            model = BicycleParams(**base["model"])
        except (KeyError, TypeError):
            model = None
        if record.get("plant") != base.get("plant") or model is None or _model_changes(record, model):
            raise CorrectionFileError(
                f"the members '{first}' and '{file}' were fitted for different plants or nominal models: an "
                "ensemble averages corrections of one model; give members learned from logs of one model"
            )


def learned_controller(
    model: BicycleParams,
    config: ControllerConfig,
    path: str | Path | None,
    *,
    plant: str,
    lag_state: bool = False,
    measured: bool = False,
    weight: float = 1.0,
    covered: bool = False,
) -> LinearizingController:
    """The linearizing controller of ``model`` with the correction at ``path`` (none if None), on a
    ``plant`` kind, which gives CarRacing's lag state (``lag_state``) or not, and a recorded car's
    measured signals (``measured``: scoring on an imported log) or not; ``weight`` w < 1 drives the
    blend u = (1 − w)·u_nominal + w·u_learned; ``covered`` holds the correction to the states it was
    fitted on (its ``coverage``, :class:`Coverage`), False lets it extrapolate.

    Raises:
        CorrectionFileError: the file is not a correction, it was fitted for another plant or model
            (:func:`check_fit`), or it takes features the plant lacks.
    """
    correction = None if path is None else load_correction(path, covered)
    names = getattr(correction, "names", ())
    if (needs := [n for n in names if n in MEASURED_FEATURES]) and not measured:
        raise CorrectionFileError(
            f"the correction '{path}' takes signals only a recorded car's log has ({', '.join(needs)}): "
            "score it offline with lfbl-report on that log; to drive a plant here, learn it without them"
        )
    needs = [n for n in names if n in LAG_FEATURES]
    if needs and not lag_state:
        raise CorrectionFileError(
            f"the correction '{path}' takes CarRacing's lag features ({', '.join(needs)}), which only the "
            "CarRacing stack gives: drive it with lfbl-collect carracing --policy stack"
        )
    if path is not None:
        check_fit(path, plant, model)
    if correction is not None and weight != 1.0:
        kind = WeightedStructured if isinstance(correction, STRUCTURED) else WeightedResidual
        correction = kind(correction, weight)
    return with_correction(model, config, correction)
