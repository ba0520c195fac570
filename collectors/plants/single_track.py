"""A car with real tyres: CommonRoad's single-track drift model, batched.

``commonroad-vehicle-models`` (``vehiclemodels``, BSD) gives the right-hand side of its single-track
model with Pacejka tyres, load transfer and wheel dynamics (``vehicle_dynamics_std``) for one state at
a time in plain Python, and parameter sets of real cars (vehicle 2: a BMW 320i). :func:`derivative`
is the same right-hand side, term for term, compiled by numba (``numba``, BSD) into a loop over a batch
of cars, so that a car's 1 ms RK4 step costs a few microseconds whether it is driven alone or with
hundreds (numpy cost about 140 µs a call whatever the batch, so a car driven alone ran 7–11× slower
than the library's plain Python: docs/benchmarks.md); the library's own function stays the oracle in
the tests (equal to 1e-9 on random states and inputs, spinning and locked wheels included).

State (the library's order, SI units): ``x, y`` position of the centre of gravity [m], ``delta`` the
front wheels' steering angle [rad], ``v`` speed at the centre of gravity [m/s], ``psi`` yaw [rad],
``r`` yaw rate [rad/s], ``beta`` slip angle at the centre of gravity [rad], ``omega_f, omega_r`` the
wheels' angular speeds [rad/s]. Input: the steering angle's rate [rad/s] and the longitudinal
acceleration [m/s²], each held to the parameter set's limits as the library holds them.
"""

from __future__ import annotations

from collections import namedtuple
from typing import NamedTuple

import numpy as np
from numba import njit
from numba.extending import register_jitable

compiled = njit(cache=True, error_model="numpy")
"""numba's compiler for the model's loops: cached beside the source, and numpy's float semantics (a
division by zero is inf or NaN, as in the numpy it replaced, not a ZeroDivisionError mid-batch). numba
keys a function's cache by its own file: after editing a function here that multi_body.py's compiled
code calls, delete collectors/plants/__pycache__/*.nb* (the tests keep their own cache, keyed by both
files: tests/conftest.py)."""

STATE = ("x", "y", "delta", "v", "psi", "r", "beta", "omega_f", "omega_r")
INPUT = ("delta_rate", "accel")
G = 9.81
"""gravity [m/s²], the library's"""
V_S, V_B = 0.2, 0.05
"""the speed [m/s] around which the model blends into the kinematic one, and the blend's width"""
V_MIN = V_S / 2
"""below this speed [m/s] the tyres' slips are not computed (the library's guard)"""
WHEEL_LAG = 0.02
"""the time constant [s] with which the kinematic blend pulls each wheel to its rolling speed"""
SERVO_GAIN = 8.0
"""the steering servo's gain [1/s]: it turns the wheels toward a commanded angle at this many times
the angle left to go, within the car's rate limit (:func:`servo_rate`)"""
SUBSTEP = 0.001
"""the longest RK4 step [s] :func:`step` takes: a tyre's slip stiffness against its wheel's inertia
makes the wheels' speeds settle in about 1.6 ms, so RK4 with 10 ms steps oscillates there (the rear
wheel then runs 11 % fast at a 1 m/s² speed-up instead of 1 %), 2 ms errs by up to 0.8 rad/s on a
braked wheel over 0.2 s, and 1 ms agrees with 0.1 ms to 1e-6 (tests/test_single_track.py)"""


TYRE = (
    "p_cx1", "p_cy1", "p_dx1", "p_dx3", "p_dy1", "p_dy3", "p_ex1", "p_ey1", "p_hx1", "p_hy1", "p_hy3",
    "p_kx1", "p_ky1", "p_vx1", "p_vy1", "p_vy3", "r_bx1", "r_bx2", "r_by1", "r_by2", "r_by3", "r_cx1",
    "r_cy1", "r_ex1", "r_ey1", "r_hx1", "r_hy1", "r_vy1", "r_vy3", "r_vy4", "r_vy5", "r_vy6",
)  # fmt: skip
"""the Pacejka coefficients of a ``vehiclemodels`` tyre (the library's names)"""
Tyre = namedtuple("Tyre", TYRE)


class CarParams(NamedTuple):
    """The numbers of a ``vehiclemodels`` parameter set this model reads (SI units). A named tuple,
    not a dataclass, so that the compiled model (numba) reads it as it is."""

    a: float
    """centre of gravity to front axle [m]"""
    b: float
    """centre of gravity to rear axle [m]"""
    m: float
    I_z: float
    h_s: float
    """height of the sprung mass's centre of gravity [m] (the load transfer's lever)"""
    R_w: float
    I_y_w: float
    T_sb: float
    """the front axle's share of the braking torque"""
    T_se: float
    """the front axle's share of the engine torque"""
    steer_min: float
    steer_max: float
    steer_rate_min: float
    steer_rate_max: float
    v_min: float
    v_max: float
    v_switch: float
    a_max: float
    tire: Tyre

    @property
    def wheelbase(self) -> float:
        return self.a + self.b


def car_params(vehicle_id: int = 2) -> CarParams:
    """The library's parameter set ``vehicle_id`` (1: Ford Escort, 2: BMW 320i, 3: VW Vanagon)."""
    from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

    p = setup_vehicle_parameters(vehicle_id=vehicle_id)
    return CarParams(
        **{k: float(getattr(p, k)) for k in ("a", "b", "m", "I_z", "h_s", "R_w", "I_y_w", "T_sb", "T_se")},
        steer_min=float(p.steering.min),
        steer_max=float(p.steering.max),
        steer_rate_min=float(p.steering.v_min),
        steer_rate_max=float(p.steering.v_max),
        v_min=float(p.longitudinal.v_min),
        v_max=float(p.longitudinal.v_max),
        v_switch=float(p.longitudinal.v_switch),
        a_max=float(p.longitudinal.a_max),
        tire=Tyre(**{k: float(getattr(p.tire, k)) for k in TYRE}),
    )


@register_jitable
def engine_accel(v, p: CarParams):
    """The most the engine speeds the car up at speed ``v`` [m/s²]: a_max up to v_switch, then
    a_max · v_switch / v (the library's constraint)."""
    return p.a_max * p.v_switch / np.maximum(v, p.v_switch)


@compiled
def held(delta: float, v: float, rate: float, accel: float, p: CarParams) -> tuple[float, float]:
    """(steering rate, acceleration) as the car takes them: the steering stops at its lock and its
    rate is bounded; the acceleration is bounded, the engine's part falls as a_max·v_switch/v above
    v_switch, and neither pushes the speed past its limits (the library's constraint functions)."""
    at_lock = (delta <= p.steer_min and rate <= 0) or (delta >= p.steer_max and rate >= 0)
    rate = 0.0 if at_lock else min(max(rate, p.steer_rate_min), p.steer_rate_max)
    at_limit = (v <= p.v_min and accel <= 0) or (v >= p.v_max and accel >= 0)
    accel = 0.0 if at_limit else (-p.a_max if accel <= -p.a_max else min(accel, engine_accel(v, p)))
    return rate, accel


@compiled
def _held_rows(x: np.ndarray, u: np.ndarray, p: CarParams) -> np.ndarray:
    out = np.empty_like(u)
    for i in range(x.shape[0]):
        out[i, 0], out[i, 1] = held(x[i, 2], x[i, 3], u[i, 0], u[i, 1], p)
    return out


def held_inputs(x: np.ndarray, u: np.ndarray, p: CarParams) -> tuple[np.ndarray, np.ndarray]:
    """(steering rate, acceleration) of each row as the car takes them (:func:`held`)."""
    taken = _held_rows(rows(x, x.shape[1]), rows(u, len(INPUT)), p)
    return taken[:, 0], taken[:, 1]


@register_jitable
def _longitudinal(slip, f_z, t: Tyre):
    """Pacejka's pure-slip longitudinal force (no camber; the library's sign and offsets)."""
    kappa = -slip + t.p_hx1
    c, d = t.p_cx1, t.p_dx1 * f_z
    b = f_z * t.p_kx1 / (c * d)
    e = t.p_ex1
    return d * np.sin(c * np.arctan(b * kappa - e * (b * kappa - np.arctan(b * kappa))) + f_z * t.p_vx1)


@register_jitable
def _lateral(alpha, f_z, t: Tyre):
    """Pacejka's pure-slip lateral force (no camber, so no offsets)."""
    c, d = t.p_cy1, t.p_dy1 * f_z
    b = f_z * t.p_ky1 / (c * d)
    e = t.p_ey1
    return d * np.sin(c * np.arctan(b * alpha - e * (b * alpha - np.arctan(b * alpha))))


@register_jitable
def cos_atan(z):
    """cos(atan z) as 1/√(1 + z²): the same number without two transcendental functions."""
    return 1.0 / np.sqrt(1.0 + z * z)


@register_jitable
def magic_cos(b, c: float, e: float, z):
    """cos(C atan(B z − E (B z − atan(B z)))): the combined-slip weighting of the magic formula."""
    return np.cos(c * np.arctan(b * z - e * (b * z - np.arctan(b * z))))


@register_jitable
def longitudinal_combined(slip, alpha, f0_x, t: Tyre):
    """The longitudinal force left when the tyre also slips sideways."""
    b = t.r_bx1 * cos_atan(t.r_bx2 * slip)
    c, e, shift = t.r_cx1, t.r_ex1, t.r_hx1
    return f0_x / magic_cos(b, c, e, shift) * magic_cos(b, c, e, alpha + shift)


@register_jitable
def _lateral_combined(slip, alpha, f_z, f0_y, t: Tyre):
    """The lateral force left when the tyre also slips along its rolling direction."""
    b = t.r_by1 * cos_atan(t.r_by2 * (alpha - t.r_by3))
    c, e, shift = t.r_cy1, t.r_ey1, t.r_hy1
    d_v = t.p_dy1 * f_z * t.r_vy1 * cos_atan(t.r_vy4 * alpha)
    s_v = d_v * np.sin(t.r_vy5 * np.arctan(t.r_vy6 * slip))
    return f0_y / magic_cos(b, c, e, shift) * magic_cos(b, c, e, slip + shift) + s_v


@register_jitable
def _tyre(slip, alpha, f_z, t: Tyre) -> tuple[float, float]:
    """One tyre's (longitudinal, lateral) force under combined slip."""
    f_x = longitudinal_combined(slip, alpha, _longitudinal(slip, f_z, t), t)
    return f_x, _lateral_combined(slip, alpha, f_z, _lateral(alpha, f_z, t), t)


@compiled
def _rates_into(s: np.ndarray, rate: float, accel: float, p: CarParams, out: np.ndarray) -> None:
    """ẋ of one car at state ``s`` under held inputs (``vehicle_dynamics_std`` term for term, blended
    into the kinematic model below 0.2 m/s as it is), written into ``out``."""
    delta, v, psi, r, beta, omega_f, omega_r = s[2], s[3], s[4], s[5], s[6], s[7], s[8]
    lf, lr, t = p.a, p.b, p.tire
    wheelbase = lf + lr
    moving = v > V_MIN
    v_safe = v if moving else 1.0  # the slips' guard, without dividing by a standing car's 0
    cos_b, sin_b, cos_d, sin_d = np.cos(beta), np.sin(beta), np.cos(delta), np.sin(delta)
    along, across = v * cos_b, v * sin_b
    alpha_f = np.arctan((across + r * lf) / (v_safe * cos_b)) - delta if moving else 0.0
    alpha_r = np.arctan((across - r * lr) / (v_safe * cos_b)) if moving else 0.0
    load = p.m / (lr + lf)  # the load transfer
    f_zf, f_zr = load * (-accel * p.h_s + G * lr), load * (accel * p.h_s + G * lf)
    rolling_f = max(0.0, along * cos_d + (across + lf * r) * sin_d)
    rolling_r = max(0.0, along)
    f_xf, f_yf = _tyre(1 - p.R_w * omega_f / max(rolling_f, V_MIN), alpha_f, f_zf, t)
    f_xr, f_yr = _tyre(1 - p.R_w * omega_r / max(rolling_r, V_MIN), alpha_r, f_zr, t)
    cos_db, sin_db = np.cos(delta - beta), np.sin(delta - beta)
    d_v = (-f_yf * sin_db + f_yr * sin_b + f_xr * cos_b + f_xf * cos_db) / p.m
    dd_psi = (f_yf * cos_d * lf - f_yr * lr + f_xf * sin_d * lf) / p.I_z
    sideways = f_yf * cos_db + f_yr * cos_b - f_xr * sin_b + f_xf * sin_db
    d_beta = -r + sideways / (p.m * v_safe) if moving else 0.0
    torque = p.m * p.R_w * accel
    brake, engine = (0.0, torque) if accel > 0 else (torque, 0.0)
    front = -p.R_w * f_xf + p.T_sb * brake + p.T_se * engine
    rear = -p.R_w * f_xr + (1 - p.T_sb) * brake + (1 - p.T_se) * engine
    d_omega_f = front / p.I_y_w if omega_f >= 0 else 0.0  # never spinning backwards
    d_omega_r = rear / p.I_y_w if omega_r >= 0 else 0.0
    # the kinematic model the library blends in at low speed
    tan_d = np.tan(delta)
    d_psi_ks = v * cos_atan(tan_d * lr / wheelbase) * tan_d / wheelbase
    d_beta_ks = (lr * rate) / (wheelbase * cos_d**2 * (1 + (tan_d**2 * lr / wheelbase) ** 2))
    dd_psi_ks = (accel * cos_b * tan_d - across * d_beta_ks * tan_d + along * rate / cos_d**2) / wheelbase
    w = 0.5 * (np.tanh((v - V_S) / V_B) + 1)
    out[0], out[1], out[2] = v * np.cos(beta + psi), v * np.sin(beta + psi), rate
    out[3] = w * d_v + (1 - w) * accel
    out[4] = w * r + (1 - w) * d_psi_ks
    out[5] = w * dd_psi + (1 - w) * dd_psi_ks
    out[6] = w * d_beta + (1 - w) * d_beta_ks
    out[7] = w * d_omega_f + (1 - w) * (rolling_f / p.R_w - max(0.0, omega_f)) / WHEEL_LAG
    out[8] = w * d_omega_r + (1 - w) * (rolling_r / p.R_w - max(0.0, omega_r)) / WHEEL_LAG


@compiled
def _derivative_rows(x: np.ndarray, u: np.ndarray, p: CarParams) -> np.ndarray:
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        rate, accel = held(x[i, 2], x[i, 3], u[i, 0], u[i, 1], p)
        _rates_into(x[i], rate, accel, p, out[i])
    return out


def derivative(x: np.ndarray, u: np.ndarray, p: CarParams) -> np.ndarray:
    """ẋ of the single-track drift model for rows of states ``x`` (N, 9) and inputs ``u`` (N, 2):
    ``vehicle_dynamics_std`` for each row, its inputs held to the car's limits first."""
    return _derivative_rows(rows(x, len(STATE)), rows(u, len(INPUT)), p)


def rows(a: np.ndarray, width: int) -> np.ndarray:
    """``a`` as the compiled loops take it: C-ordered float rows of ``width``."""
    return np.ascontiguousarray(np.asarray(a, dtype=float).reshape(-1, width))


@register_jitable
def rk4_stage(s: np.ndarray, k: np.ndarray, j: int, dt: float, stage: np.ndarray) -> None:
    """After RK4's ``j``-th slope ``k[j]`` at ``s``, the state its next slope is taken at (none after
    the fourth)."""
    if j < 3:
        h = 0.5 * dt if j < 2 else dt
        for c in range(s.shape[0]):
            stage[c] = s[c] + h * k[j, c]


@register_jitable
def rk4_advance(s: np.ndarray, k: np.ndarray, dt: float, wheels_from: int, wheels_to: int) -> None:
    """``s`` one classical RK4 step of ``dt`` on from its four slopes ``k``, the wheels' speeds (columns
    ``wheels_from`` up to ``wheels_to``) kept at or above 0: the library's rule, applied to the state
    and not only inside its right-hand side. Both tyre models step this way."""
    for c in range(s.shape[0]):
        s[c] = s[c] + dt / 6.0 * (k[0, c] + 2 * k[1, c] + 2 * k[2, c] + k[3, c])
    for c in range(wheels_from, wheels_to):
        s[c] = max(s[c], 0.0)


@compiled
def _step_rows(x: np.ndarray, u: np.ndarray, p: CarParams, dt: float, n: int) -> np.ndarray:
    """Each car ``n`` RK4 steps of ``dt`` with its inputs held, element by element so that nothing is
    allocated inside the loop."""
    out = x.copy()
    k, stage = np.empty((4, x.shape[1])), np.empty(x.shape[1])
    for i in range(x.shape[0]):
        s = out[i]
        for _ in range(n):
            for j in range(4):
                at = s if j == 0 else stage
                rate, accel = held(at[2], at[3], u[i, 0], u[i, 1], p)
                _rates_into(at, rate, accel, p, k[j])
                rk4_stage(s, k, j, dt, stage)
            rk4_advance(s, k, dt, 7, 9)
    return out


def substeps(dt: float) -> int:
    """The RK4 steps of at most :data:`SUBSTEP` that make up ``dt`` seconds."""
    return max(1, int(np.ceil(dt / SUBSTEP - 1e-9)))


def rk4_step(x: np.ndarray, u: np.ndarray, p: CarParams, dt: float) -> np.ndarray:
    """One RK4 step of ``dt`` seconds with ``u`` held."""
    return _step_rows(rows(x, len(STATE)), rows(u, len(INPUT)), p, dt, 1)


def step(x: np.ndarray, u: np.ndarray, p: CarParams, dt: float) -> np.ndarray:
    """The state ``dt`` seconds on with ``u`` held, in RK4 steps of at most :data:`SUBSTEP`."""
    n = substeps(dt)
    return _step_rows(rows(x, len(STATE)), rows(u, len(INPUT)), p, dt / n, n)


def servo_rate(command: np.ndarray, x: np.ndarray, p: CarParams) -> np.ndarray:
    """The steering rate [rad/s] the servo turns at toward the commanded angles ``command`` [rad]."""
    return np.clip(SERVO_GAIN * (command - x[:, 2]), p.steer_rate_min, p.steer_rate_max)


def body_acceleration(x: np.ndarray, u: np.ndarray, p: CarParams) -> np.ndarray:
    """The centre of gravity's acceleration in the body frame (forward, left) [m/s²] under inputs
    ``u``: what an IMU there reads, before its bias and noise."""
    rates = derivative(x, u, p)
    v, beta = x[:, 3], x[:, 6]
    turning = rates[:, 6] + rates[:, 4]  # the velocity's direction turns at β̇ + ψ̇
    along = rates[:, 3]
    return np.column_stack(
        [along * np.cos(beta) - v * turning * np.sin(beta), along * np.sin(beta) + v * turning * np.cos(beta)]
    )
