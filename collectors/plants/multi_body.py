"""A car with real tyres and a body: CommonRoad's multi-body model, batched.

``vehiclemodels.vehicle_dynamics_mb`` is the library's multi-body model (after the US Department of
Transportation's): a sprung mass that rolls, pitches and heaves on its suspension, two unsprung axles
that roll, heave and move sideways on compliant joints, four wheels with their own speeds, Pacejka
tyres with combined slip and camber from the suspension's travel, each tyre's load from its own
deflection. :func:`derivative` is the same right-hand side, term for term, compiled by numba into a
loop over a batch of cars (as :mod:`collectors.plants.single_track` is); the library's function is the
oracle in the tests (1e-9 on random states and inputs, wheels rolling, spinning, locked and turning
backwards, the low-speed switch to the kinematic model).

State (the library's order, 29 numbers, SI units): see :data:`STATE`. Input: the steering angle's
rate [rad/s] and the longitudinal acceleration [m/s²], held to the parameter set's limits as the
library holds them (:func:`collectors.plants.single_track.held`). An initial state comes from
the library's own ``init_mb`` (:func:`initial_state`).
"""

from __future__ import annotations

from collections import namedtuple
from typing import NamedTuple

import numpy as np
from numba.extending import register_jitable

from collectors.plants.single_track import (
    CarParams,
    Tyre,
    car_params,
    compiled,
    cos_atan,
    held,
    longitudinal_combined,
    magic_cos,
    rk4_advance,
    rk4_stage,
    rows,
    substeps,
)

STATE = (
    "x", "y", "delta", "v_x", "psi", "r",
    "roll", "roll_rate", "pitch", "pitch_rate", "v_y", "z", "v_z",
    "roll_f", "roll_rate_f", "v_y_f", "z_f", "v_z_f",
    "roll_r", "roll_rate_r", "v_y_r", "z_r", "v_z_r",
    "omega_lf", "omega_rf", "omega_lr", "omega_rr",
    "delta_y_f", "delta_y_r",
)  # fmt: skip
"""the sprung mass (position, steering, velocity along, yaw, yaw rate, roll, pitch, sideways velocity,
heave), the front and rear unsprung masses (roll, sideways velocity, heave), the four wheels' angular
speeds, the compliant joints' sideways deflections"""
G = 9.81
Sums = namedtuple("Sums", "x n y_s l z_s m_s l_uf l_ur z_uf z_ur y_uf y_ur")
"""the forces [N] and moments [N m] on the sprung mass (along x and y, yaw n, roll l, vertical z_s,
pitch m_s) and the front and rear unsprung axles (roll, vertical, sideways)"""
V_KINEMATIC = 0.1
"""below this |v_x| [m/s] the library switches to the kinematic model and computes no slips"""


class BodyParams(NamedTuple):
    """The numbers of a parameter set the multi-body model reads beyond :class:`CarParams` (SI)."""

    m_s: float
    """sprung mass [kg]"""
    m_uf: float
    m_ur: float
    I_Phi_s: float
    """the sprung mass's roll inertia [kg m²]"""
    I_y_s: float
    I_xz_s: float
    I_uf: float
    I_ur: float
    K_sf: float
    """front suspension spring [N/m]"""
    K_sdf: float
    K_sr: float
    K_sdr: float
    K_tsf: float
    """front anti-roll bar [N m/rad]"""
    K_tsr: float
    K_ras: float
    """the compliant joints' lateral stiffness [N/m]"""
    K_rad: float
    K_zt: float
    """a tyre's vertical stiffness [N/m]"""
    K_lt: float
    T_f: float
    """front track width [m]"""
    T_r: float
    h_raf: float
    h_rar: float
    D_f: float
    """camber per suspension travel [rad/m]"""
    D_r: float
    E_f: float
    E_r: float


def body_params(vehicle_id: int = 2) -> BodyParams:
    from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

    p = setup_vehicle_parameters(vehicle_id=vehicle_id)
    return BodyParams(**{name: float(getattr(p, name)) for name in BodyParams._fields})


@register_jitable
def _longitudinal(slip, gamma, f_z, t: Tyre):
    """Pacejka's pure-slip longitudinal force with camber (the library's formula_longitudinal)."""
    kappa = -slip + t.p_hx1
    c, d = t.p_cx1, t.p_dx1 * (1 - t.p_dx3 * gamma**2) * f_z
    b = f_z * t.p_kx1 / (c * d)
    e = t.p_ex1
    return d * np.sin(c * np.arctan(b * kappa - e * (b * kappa - np.arctan(b * kappa))) + f_z * t.p_vx1)


@register_jitable
def _lateral(alpha, gamma, f_z, t: Tyre):
    """Pacejka's pure-slip lateral force with camber and its friction coefficient μ_y."""
    sign = np.sign(gamma)
    alpha_y = alpha + sign * (t.p_hy1 + t.p_hy3 * np.abs(gamma))
    s_v = sign * f_z * (t.p_vy1 + t.p_vy3 * np.abs(gamma))
    mu = t.p_dy1 * (1 - t.p_dy3 * gamma**2)
    c, d = t.p_cy1, mu * f_z
    b = f_z * t.p_ky1 / (c * d)
    e = t.p_ey1
    return d * np.sin(c * np.arctan(b * alpha_y - e * (b * alpha_y - np.arctan(b * alpha_y)))) + s_v, mu


@register_jitable
def _lateral_combined(slip, alpha, gamma, mu, f_z, f0_y, t: Tyre):
    b = t.r_by1 * cos_atan(t.r_by2 * (alpha - t.r_by3))
    c, e, shift = t.r_cy1, t.r_ey1, t.r_hy1
    d_v = mu * f_z * (t.r_vy1 + t.r_vy3 * gamma) * cos_atan(t.r_vy4 * alpha)
    s_v = d_v * np.sin(t.r_vy5 * np.arctan(t.r_vy6 * slip))
    return f0_y / magic_cos(b, c, e, shift) * magic_cos(b, c, e, slip + shift) + s_v


@compiled
def _corners(s: np.ndarray, p: CarParams, q: BodyParams, kinematic: bool, out: np.ndarray) -> None:
    """Per corner (LF, RF, LR, RR), the rows of ``out``: the tyre's longitudinal, lateral and vertical
    force and the suspension's travel and its rate there."""
    delta, v_x, r, v_y, roll, pitch = s[2], s[3], s[5], s[10], s[6], s[8]
    cos_d, sin_d = np.cos(delta), np.sin(delta)
    for k in range(4):
        front = k < 2
        side = 1.0 if k % 2 == 0 else -1.0  # left +, right −
        half = 0.5 * q.T_f if front else 0.5 * q.T_r
        axle = 13 if front else 18  # the axle's roll, roll rate, sideways velocity, heave, heave rate
        axle_roll, axle_z = s[axle], s[axle + 3]
        f_z = (axle_z + p.R_w * (np.cos(axle_roll) - 1) - side * half * np.sin(axle_roll)) * q.K_zt
        along = v_x + side * half * r
        rolling = max(along * cos_d + (v_y + p.a * r) * sin_d if front else along, 0.0)  # no backward spin
        # the library divides by the rolling speed: where that is 0 it raises, here the slip is 1 − R_w ω
        slip = 0.0 if kinematic else 1 - p.R_w * s[23 + k] / (rolling if rolling > 0 else 1.0)
        lever = (p.a * r if front else -p.b * r) - s[axle + 1] * (p.R_w - axle_z)
        alpha = 0.0 if kinematic else np.arctan((v_y + lever) / along) - (delta if front else 0.0)
        arm = p.a if front else -p.b
        z_s = (p.h_s - p.R_w + axle_z - s[11]) / np.cos(roll) - p.h_s + p.R_w + arm * pitch
        z_s = z_s + side * half * (roll - axle_roll)
        dz_s = s[axle + 4] - s[12] + arm * s[9] + side * half * (s[7] - s[axle + 1])
        gamma = roll + side * ((q.D_f if front else q.D_r) * z_s + (q.E_f if front else q.E_r) * z_s**2)
        t = p.tire
        f0_y, mu = _lateral(alpha, gamma, f_z, t)
        out[k, 0] = longitudinal_combined(slip, alpha, _longitudinal(slip, gamma, f_z, t), t)
        out[k, 1] = _lateral_combined(slip, alpha, gamma, mu, f_z, f0_y, t)
        out[k, 2], out[k, 3], out[k, 4] = f_z, z_s, dz_s


@compiled
def _joints_and_springs(s: np.ndarray, corners: np.ndarray, p: CarParams, q: BodyParams):
    """The compliant joints' lateral forces (front, rear) and the four suspension forces (LF, RF, LR,
    RR; bump stops, squat and lift neglected, as in the library)."""
    roll, cos_roll, sin_roll = s[6], np.cos(s[6]), np.sin(s[6])
    joints = np.empty(2)
    for j in range(2):
        axle, lever, h = (13, p.a, q.h_raf) if j == 0 else (18, -p.b, q.h_rar)
        roll_u, rate_u, vy_u, z_u, vz_u, deflection = (
            s[axle],
            s[axle + 1],
            s[axle + 2],
            s[axle + 3],
            s[axle + 4],
            s[27 + j],
        )
        dz = p.h_s - p.R_w + z_u - s[11]
        joint = dz * sin_roll - deflection * cos_roll - (h - p.R_w) * np.sin(roll - roll_u)
        joint_rate = (
            (dz * cos_roll + deflection * sin_roll) * s[7] + (vz_u - s[12]) * sin_roll
            - (s[10] + lever * s[5] - vy_u) * cos_roll
            - (h - p.R_w) * np.cos(roll - roll_u) * (s[7] - rate_u)
        )  # fmt: skip
        joints[j] = joint * q.K_ras + joint_rate * q.K_rad
    springs = np.empty(4)
    for k in range(4):
        front = k < 2
        static = (p.b if front else p.a) * q.m_s * G / (2 * (p.a + p.b))
        bar = (q.K_tsf / q.T_f if front else q.K_tsr / q.T_r) * (1.0 if k % 2 == 0 else -1.0)
        twist = roll - (s[13] if front else s[18])
        spring, damper = (q.K_sf, q.K_sdf) if front else (q.K_sr, q.K_sdr)
        springs[k] = static - corners[k, 3] * spring - corners[k, 4] * damper + twist * bar
    return joints, springs


@compiled
def _body_sums(s: np.ndarray, corners: np.ndarray, p: CarParams, q: BodyParams):
    """The forces and moments on the sprung mass and the two unsprung axles (the library's sums)."""
    (f_raf, f_rar), (f_slf, f_srf, f_slr, f_srr) = _joints_and_springs(s, corners, p, q)
    fx_lf, fx_rf, fx_lr, fx_rr = corners[0, 0], corners[1, 0], corners[2, 0], corners[3, 0]
    fy_lf, fy_rf, fy_lr, fy_rr = corners[0, 1], corners[1, 1], corners[2, 1], corners[3, 1]
    f_zlf, f_zrf, f_zlr, f_zrr = corners[0, 2], corners[1, 2], corners[2, 2], corners[3, 2]
    cos_d, sin_d, cos_roll, sin_roll = np.cos(s[2]), np.sin(s[2]), np.cos(s[6]), np.sin(s[6])
    fx_f, fy_f, all_springs = fx_lf + fx_rf, fy_lf + fy_rf, f_slf + f_slr + f_srf + f_srr
    roll_f, roll_r, half_f, half_r = s[13], s[18], 0.5 * q.T_f, 0.5 * q.T_r
    return Sums(
        x=fx_lr + fx_rr + fx_f * cos_d - fy_f * sin_d,
        n=fy_f * p.a * cos_d + fx_f * p.a * sin_d + (fy_rf - fy_lf) * half_f * sin_d
        + (fx_lf - fx_rf) * half_f * cos_d + (fx_lr - fx_rr) * half_r - (fy_lr + fy_rr) * p.b,
        y_s=(f_raf + f_rar) * cos_roll + all_springs * sin_roll,
        l=half_f * f_slf + half_r * f_slr - half_f * f_srf - half_r * f_srr
        - f_raf / cos_roll * (p.h_s - s[11] - p.R_w + s[16] - (q.h_raf - p.R_w) * np.cos(roll_f))
        - f_rar / cos_roll * (p.h_s - s[11] - p.R_w + s[21] - (q.h_rar - p.R_w) * np.cos(roll_r)),
        z_s=all_springs * cos_roll - (f_raf + f_rar) * sin_roll,
        m_s=p.a * (f_slf + f_srf) - p.b * (f_slr + f_srr)
        + (fx_f * cos_d - fy_f * sin_d + fx_lr + fx_rr) * (p.h_s - s[11]),
        l_uf=half_f * f_srf - half_f * f_slf - f_raf * (q.h_raf - p.R_w)
        + f_zlf * (p.R_w * np.sin(roll_f) + half_f * np.cos(roll_f) - q.K_lt * fy_lf)
        - f_zrf * (-p.R_w * np.sin(roll_f) + half_f * np.cos(roll_f) + q.K_lt * fy_rf)
        - (fy_f * cos_d + fx_f * sin_d) * (p.R_w - s[16]),
        l_ur=half_r * f_srr - half_r * f_slr - f_rar * (q.h_rar - p.R_w)
        + f_zlr * (p.R_w * np.sin(roll_r) + half_r * np.cos(roll_r) - q.K_lt * fy_lr)
        - f_zrr * (-p.R_w * np.sin(roll_r) + half_r * np.cos(roll_r) + q.K_lt * fy_rr)
        - (fy_lr + fy_rr) * (p.R_w - s[21]),
        z_uf=f_zlf + f_zrf + f_raf * sin_roll - (f_slf + f_srf) * cos_roll,
        z_ur=f_zlr + f_zrr + f_rar * sin_roll - (f_slr + f_srr) * cos_roll,
        y_uf=fy_f * cos_d + fx_f * sin_d - f_raf * cos_roll - (f_slf + f_srf) * sin_roll,
        y_ur=fy_lr + fy_rr - f_rar * cos_roll - (f_slr + f_srr) * sin_roll,
    )  # fmt: skip


@compiled
def _rates_into(
    s: np.ndarray, rate: float, accel: float, p: CarParams, q: BodyParams, out: np.ndarray
) -> None:
    """ẋ of one car at state ``s`` under held inputs (``vehicle_dynamics_mb`` term for term, its
    in-place clamp of backward-turning wheels aside), written into ``out``."""
    kinematic = abs(s[3]) < V_KINEMATIC
    corners = np.empty((4, 5))
    _corners(s, p, q, kinematic, corners)
    f = _body_sums(s, corners, p, q)
    delta, v_x, psi, r, v_y = s[2], s[3], s[4], s[5], s[10]
    cos_d, cos_roll, sin_roll = np.cos(delta), np.cos(s[6]), np.sin(s[6])
    # ẋ, ẏ, δ̇, v̇_x, ψ̇, ṙ: the dynamic model, or the kinematic one (about the centre of gravity) below
    # V_KINEMATIC, as the library switches (its kinematic yaw uses the roll angle, s[6])
    wheelbase = p.a + p.b
    if kinematic:
        tan_d = np.tan(delta)
        beta_ks = np.arctan(tan_d * p.b / wheelbase)
        d_beta_ks = (p.b * rate) / (wheelbase * cos_d**2 * (1 + (tan_d**2 * p.b / wheelbase) ** 2))
        dd_psi_ks = (
            accel * cos_roll * tan_d - v_x * sin_roll * d_beta_ks * tan_d + v_x * cos_roll * rate / cos_d**2
        )
        out[0], out[1] = v_x * np.cos(beta_ks + psi), v_x * np.sin(beta_ks + psi)
        out[3], out[4], out[5] = accel, v_x * np.cos(beta_ks) * tan_d / wheelbase, dd_psi_ks / wheelbase
    else:
        beta, speed = np.arctan(v_y / v_x), np.sqrt(v_x**2 + v_y**2)
        out[0], out[1] = np.cos(beta + psi) * speed, np.sin(beta + psi) * speed
        out[3], out[4] = f.x / p.m + r * v_y, r
        out[5] = (f.n + q.I_xz_s / q.I_Phi_s * f.l) / (p.I_z - q.I_xz_s**2 / q.I_Phi_s)
    out[2] = rate
    yaw_v = r * v_x
    out[6], out[7] = s[7], (q.I_xz_s / p.I_z * f.n + f.l) / (q.I_Phi_s - q.I_xz_s**2 / p.I_z)
    out[8], out[9] = s[9], f.m_s / q.I_y_s
    out[10], out[11], out[12] = f.y_s / q.m_s - yaw_v, s[12], G - f.z_s / q.m_s
    out[13], out[14] = s[14], f.l_uf / q.I_uf
    out[15], out[16], out[17] = f.y_uf / q.m_uf - yaw_v, s[17], G - f.z_uf / q.m_uf
    out[18], out[19] = s[19], f.l_ur / q.I_ur
    out[20], out[21], out[22] = f.y_ur / q.m_ur - yaw_v, s[22], G - f.z_ur / q.m_ur
    # the four wheels: the drive and brake torques (split by T_se, T_sb) against the tyres' longitudinal
    # forces; none for a wheel turning backwards
    torque = p.m * p.R_w * accel
    brake, engine = (0.0, torque) if accel > 0 else (torque, 0.0)
    for k in range(4):
        share_b, share_e = (p.T_sb, p.T_se) if k < 2 else (1 - p.T_sb, 1 - p.T_se)
        wheel = 0.5 * share_b * brake + 0.5 * share_e * engine - p.R_w * corners[k, 0]
        out[23 + k] = 0.0 if s[23 + k] < 0 else wheel / p.I_y_w
    out[27] = s[10] + p.a * s[5] - s[15]  # the compliant joints' sideways deflection rates
    out[28] = s[10] - p.b * s[5] - s[20]


@compiled
def _derivative_rows(x: np.ndarray, u: np.ndarray, p: CarParams, q: BodyParams) -> np.ndarray:
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        rate, accel = held(x[i, 2], x[i, 3], u[i, 0], u[i, 1], p)
        _rates_into(x[i], rate, accel, p, q, out[i])
    return out


def derivative(x: np.ndarray, u: np.ndarray, p: CarParams, q: BodyParams) -> np.ndarray:
    """ẋ of the multi-body model for rows of states ``x`` (N, 29) and inputs ``u`` (N, 2):
    ``vehicle_dynamics_mb`` for each row, its inputs held to the car's limits first."""
    return _derivative_rows(rows(x, len(STATE)), rows(u, 2), p, q)


@compiled
def _step_rows(x: np.ndarray, u: np.ndarray, p: CarParams, q: BodyParams, dt: float, n: int) -> np.ndarray:
    """Each car ``n`` RK4 steps of ``dt`` with its inputs held (the single-track's arithmetic)."""
    out = x.copy()
    k, stage = np.empty((4, x.shape[1])), np.empty(x.shape[1])
    for i in range(x.shape[0]):
        s = out[i]
        for _ in range(n):
            for j in range(4):
                at = s if j == 0 else stage
                rate, accel = held(at[2], at[3], u[i, 0], u[i, 1], p)
                _rates_into(at, rate, accel, p, q, k[j])
                rk4_stage(s, k, j, dt, stage)
            rk4_advance(s, k, dt, 23, 27)
    return out


def rk4_step(x: np.ndarray, u: np.ndarray, p: CarParams, q: BodyParams, dt: float) -> np.ndarray:
    """One RK4 step of ``dt`` seconds with ``u`` held."""
    return _step_rows(rows(x, len(STATE)), rows(u, 2), p, q, dt, 1)


def step(x: np.ndarray, u: np.ndarray, p: CarParams, q: BodyParams, dt: float) -> np.ndarray:
    """The state ``dt`` seconds on with ``u`` held, in RK4 steps of at most the single-track's SUBSTEP."""
    n = substeps(dt)
    return _step_rows(rows(x, len(STATE)), rows(u, 2), p, q, dt / n, n)


def initial_state(start: np.ndarray, vehicle_id: int = 2) -> np.ndarray:
    """29-state rows from rows of (x, y, δ, v, ψ, ψ̇, β): the library's ``init_mb`` (the suspension at
    rest under the car's weight, the wheels rolling)."""
    from vehiclemodels.init_mb import init_mb
    from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

    p = setup_vehicle_parameters(vehicle_id=vehicle_id)
    return np.array([init_mb(list(map(float, row)), p) for row in np.atleast_2d(start)])


__all__ = ["STATE", "BodyParams", "body_params", "car_params", "derivative", "initial_state", "step"]
