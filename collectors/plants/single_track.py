"""A car with real tyres: CommonRoad's single-track drift model, batched.

``commonroad-vehicle-models`` (``vehiclemodels``, BSD) gives the right-hand side of its single-track
model with Pacejka tyres, load transfer and wheel dynamics (``vehicle_dynamics_std``) for one state at
a time in plain Python, and parameter sets of real cars (vehicle 2: a BMW 320i). :func:`derivative`
is the same right-hand side for a batch of states in numpy, term for term, so that rollouts of
hundreds of cars cost what one does there; the library's own function stays the oracle in the tests
(equal to 1e-9 on random states and inputs, spinning and locked wheels included).

State (the library's order, SI units): ``x, y`` position of the centre of gravity [m], ``delta`` the
front wheels' steering angle [rad], ``v`` speed at the centre of gravity [m/s], ``psi`` yaw [rad],
``r`` yaw rate [rad/s], ``beta`` slip angle at the centre of gravity [rad], ``omega_f, omega_r`` the
wheels' angular speeds [rad/s]. Input: the steering angle's rate [rad/s] and the longitudinal
acceleration [m/s²], each held to the parameter set's limits as the library holds them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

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


@dataclass(frozen=True)
class CarParams:
    """The numbers of a ``vehiclemodels`` parameter set this model reads (SI units)."""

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
    tire: dict[str, float]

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
        tire={k: float(v) for k, v in vars(p.tire).items()},
    )


def engine_accel(v: np.ndarray, p: CarParams) -> np.ndarray:
    """The most the engine speeds the car up at speed ``v`` [m/s²]: a_max up to v_switch, then
    a_max · v_switch / v (the library's constraint)."""
    return np.where(v > p.v_switch, p.a_max * p.v_switch / np.where(v > p.v_switch, v, 1.0), p.a_max)


def held_inputs(x: np.ndarray, u: np.ndarray, p: CarParams) -> tuple[np.ndarray, np.ndarray]:
    """(steering rate, acceleration) as the car takes them: the steering stops at its lock and its
    rate is bounded; the acceleration is bounded, the engine's part falls as a_max·v_switch/v above
    v_switch, and neither pushes the speed past its limits (the library's constraint functions)."""
    delta, v = x[:, 2], x[:, 3]
    rate = u[:, 0]
    at_lock = ((delta <= p.steer_min) & (rate <= 0)) | ((delta >= p.steer_max) & (rate >= 0))
    rate = np.where(at_lock, 0.0, np.clip(rate, p.steer_rate_min, p.steer_rate_max))
    accel = u[:, 1]
    engine = engine_accel(v, p)
    at_limit = ((v <= p.v_min) & (accel <= 0)) | ((v >= p.v_max) & (accel >= 0))
    accel = np.where(at_limit, 0.0, np.where(accel <= -p.a_max, -p.a_max, np.minimum(accel, engine)))
    return rate, accel


def _longitudinal(slip: np.ndarray, f_z: np.ndarray, t: dict) -> np.ndarray:
    """Pacejka's pure-slip longitudinal force (no camber; the library's sign and offsets)."""
    kappa = -slip + t["p_hx1"]
    c, d = t["p_cx1"], t["p_dx1"] * f_z
    b = f_z * t["p_kx1"] / (c * d)
    e = t["p_ex1"]
    return d * np.sin(c * np.arctan(b * kappa - e * (b * kappa - np.arctan(b * kappa))) + f_z * t["p_vx1"])


def _lateral(alpha: np.ndarray, f_z: np.ndarray, t: dict) -> np.ndarray:
    """Pacejka's pure-slip lateral force (no camber, so no offsets)."""
    c, d = t["p_cy1"], t["p_dy1"] * f_z
    b = f_z * t["p_ky1"] / (c * d)
    e = t["p_ey1"]
    return d * np.sin(c * np.arctan(b * alpha - e * (b * alpha - np.arctan(b * alpha))))


def cos_atan(z):
    """cos(atan z) as 1/√(1 + z²): the same number without two transcendental functions (the plant
    step is bound by them: docs/experiments/tyres.md)."""
    return 1.0 / np.sqrt(1.0 + z * z)


def magic_cos(b, c: float, e: float, z):
    """cos(C atan(B z − E (B z − atan(B z)))): the combined-slip weighting of the magic formula."""
    return np.cos(c * np.arctan(b * z - e * (b * z - np.arctan(b * z))))


def longitudinal_combined(slip, alpha, f0_x, t: dict) -> np.ndarray:
    """The longitudinal force left when the tyre also slips sideways."""
    b = t["r_bx1"] * cos_atan(t["r_bx2"] * slip)
    c, e, shift = t["r_cx1"], t["r_ex1"], t["r_hx1"]
    return f0_x / magic_cos(b, c, e, shift) * magic_cos(b, c, e, alpha + shift)


def _lateral_combined(slip, alpha, f_z, f0_y, t: dict) -> np.ndarray:
    """The lateral force left when the tyre also slips along its rolling direction."""
    b = t["r_by1"] * cos_atan(t["r_by2"] * (alpha - t["r_by3"]))
    c, e, shift = t["r_cy1"], t["r_ey1"], t["r_hy1"]
    d_v = t["p_dy1"] * f_z * t["r_vy1"] * cos_atan(t["r_vy4"] * alpha)
    s_v = d_v * np.sin(t["r_vy5"] * np.arctan(t["r_vy6"] * slip))
    return f0_y / magic_cos(b, c, e, shift) * magic_cos(b, c, e, slip + shift) + s_v


def derivative(x: np.ndarray, u: np.ndarray, p: CarParams) -> np.ndarray:
    """ẋ of the single-track drift model for rows of states ``x`` (N, 9) and inputs ``u`` (N, 2):
    ``vehicle_dynamics_std`` for each row, blended into the kinematic model below 0.2 m/s as it is.
    The two axles' tyres are evaluated together, as rows of (2, N) arrays (front, rear)."""
    x = np.asarray(x, dtype=float)
    rate, accel = held_inputs(x, np.asarray(u, dtype=float), p)
    _, _, delta, v, psi, r, beta, omega_f, omega_r = x.T
    lf, lr, wheelbase, t = p.a, p.b, p.wheelbase, p.tire
    moving = v > V_MIN
    v_safe = np.where(moving, v, 1.0)  # the slips' guard, without dividing by a standing car's 0
    cos_b, sin_b, cos_d, sin_d = np.cos(beta), np.sin(beta), np.cos(delta), np.sin(delta)
    along, across = v * cos_b, v * sin_b
    alpha = np.arctan(np.stack([across + r * lf, across - r * lr]) / (v_safe * cos_b))
    alpha = np.where(moving, alpha - np.stack([delta, np.zeros_like(delta)]), 0.0)
    f_z = (p.m / (lr + lf)) * np.stack([-accel * p.h_s + G * lr, accel * p.h_s + G * lf])  # load transfer
    rolling = np.maximum(0.0, np.stack([along * cos_d + (across + p.a * r) * sin_d, along]))
    omega = np.stack([omega_f, omega_r])
    slip = 1 - p.R_w * omega / np.maximum(rolling, V_MIN)
    (f_xf, f_xr) = longitudinal_combined(slip, alpha, _longitudinal(slip, f_z, t), t)
    (f_yf, f_yr) = _lateral_combined(slip, alpha, f_z, _lateral(alpha, f_z, t), t)
    cos_db, sin_db = np.cos(delta - beta), np.sin(delta - beta)
    d_v = (-f_yf * sin_db + f_yr * sin_b + f_xr * cos_b + f_xf * cos_db) / p.m
    dd_psi = (f_yf * cos_d * lf - f_yr * lr + f_xf * sin_d * lf) / p.I_z
    sideways = f_yf * cos_db + f_yr * cos_b - f_xr * sin_b + f_xf * sin_db
    d_beta = np.where(moving, -r + sideways / (p.m * v_safe), 0.0)
    torque = p.m * p.R_w * accel
    brake, engine = np.where(accel > 0, 0.0, torque), np.where(accel > 0, torque, 0.0)
    front = -p.R_w * f_xf + p.T_sb * brake + p.T_se * engine
    rear = -p.R_w * f_xr + (1 - p.T_sb) * brake + (1 - p.T_se) * engine
    d_omega = np.where(omega >= 0, np.stack([front, rear]) / p.I_y_w, 0.0)  # never spinning backwards
    omega = np.maximum(0.0, omega)
    # the kinematic model the library blends in at low speed
    tan_d = np.tan(delta)
    d_psi_ks = v * cos_atan(tan_d * lr / wheelbase) * tan_d / wheelbase
    d_beta_ks = (lr * rate) / (wheelbase * cos_d**2 * (1 + (tan_d**2 * lr / wheelbase) ** 2))
    dd_psi_ks = (accel * cos_b * tan_d - across * d_beta_ks * tan_d + along * rate / cos_d**2) / wheelbase
    w = 0.5 * (np.tanh((v - V_S) / V_B) + 1)
    d_omega_ks = (rolling / p.R_w - omega) / WHEEL_LAG
    return np.column_stack(
        [
            v * np.cos(beta + psi),
            v * np.sin(beta + psi),
            rate,
            w * d_v + (1 - w) * accel,
            w * r + (1 - w) * d_psi_ks,
            w * dd_psi + (1 - w) * dd_psi_ks,
            w * d_beta + (1 - w) * d_beta_ks,
            (w * d_omega + (1 - w) * d_omega_ks).T,
        ]
    )


def rk4(rate: Callable[[np.ndarray], np.ndarray], x: np.ndarray, dt: float, wheels: slice) -> np.ndarray:
    """One classical Runge–Kutta step of ``dt`` seconds of ẋ = ``rate(x)``; the wheels' speeds (the
    columns ``wheels``) are kept at or above 0 (the library's rule, applied to the state and not only
    inside its right-hand side). Both tyre models step this way."""
    k1 = rate(x)
    k2 = rate(x + 0.5 * dt * k1)
    k3 = rate(x + 0.5 * dt * k2)
    k4 = rate(x + dt * k3)
    out = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    out[:, wheels] = np.maximum(out[:, wheels], 0.0)
    return out


def substeps(dt: float) -> int:
    """The RK4 steps of at most :data:`SUBSTEP` that make up ``dt`` seconds."""
    return max(1, int(np.ceil(dt / SUBSTEP - 1e-9)))


def rk4_step(x: np.ndarray, u: np.ndarray, p: CarParams, dt: float) -> np.ndarray:
    """One RK4 step of ``dt`` seconds with ``u`` held (:func:`rk4`)."""
    return rk4(lambda s: derivative(s, u, p), x, dt, slice(7, 9))


def step(x: np.ndarray, u: np.ndarray, p: CarParams, dt: float) -> np.ndarray:
    """The state ``dt`` seconds on with ``u`` held, in RK4 steps of at most :data:`SUBSTEP`."""
    n = substeps(dt)
    for _ in range(n):
        x = rk4_step(x, u, p, dt / n)
    return x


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
