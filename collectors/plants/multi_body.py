"""A car with real tyres and a body: CommonRoad's multi-body model, batched.

``vehiclemodels.vehicle_dynamics_mb`` is the library's multi-body model (after the US Department of
Transportation's): a sprung mass that rolls, pitches and heaves on its suspension, two unsprung axles
that roll, heave and move sideways on compliant joints, four wheels with their own speeds, Pacejka
tyres with combined slip and camber from the suspension's travel, each tyre's load from its own
deflection. :func:`derivative` is the same right-hand side for a batch of states in numpy, term for
term; the library's function is the oracle in the tests (1e-9 on random states and inputs, wheels
rolling, spinning, locked and turning backwards, the low-speed switch to the kinematic model).

State (the library's order, 29 numbers, SI units): see :data:`STATE`. Input: the steering angle's
rate [rad/s] and the longitudinal acceleration [m/s²], held to the parameter set's limits as the
library holds them (:func:`collectors.plants.single_track.held_inputs`). An initial state comes from
the library's own ``init_mb`` (:func:`initial_state`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from collectors.plants.single_track import (
    CarParams,
    Tyre,
    car_params,
    cos_atan,
    held_inputs,
    longitudinal_combined,
    magic_cos,
    rk4,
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
V_KINEMATIC = 0.1
"""below this |v_x| [m/s] the library switches to the kinematic model and computes no slips"""


@dataclass(frozen=True)
class BodyParams:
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
    return BodyParams(**{f.name: float(getattr(p, f.name)) for f in fields(BodyParams)})


def _longitudinal(slip, gamma, f_z, t: Tyre):
    """Pacejka's pure-slip longitudinal force with camber (the library's formula_longitudinal)."""
    kappa = -slip + t.p_hx1
    c, d = t.p_cx1, t.p_dx1 * (1 - t.p_dx3 * gamma**2) * f_z
    b = f_z * t.p_kx1 / (c * d)
    e = t.p_ex1
    return d * np.sin(c * np.arctan(b * kappa - e * (b * kappa - np.arctan(b * kappa))) + f_z * t.p_vx1)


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


def _lateral_combined(slip, alpha, gamma, mu, f_z, f0_y, t: Tyre):
    b = t.r_by1 * cos_atan(t.r_by2 * (alpha - t.r_by3))
    c, e, shift = t.r_cy1, t.r_ey1, t.r_hy1
    d_v = mu * f_z * (t.r_vy1 + t.r_vy3 * gamma) * cos_atan(t.r_vy4 * alpha)
    s_v = d_v * np.sin(t.r_vy5 * np.arctan(t.r_vy6 * slip))
    return f0_y / magic_cos(b, c, e, shift) * magic_cos(b, c, e, slip + shift) + s_v


def _tyre_forces(x: np.ndarray, p: CarParams, q: BodyParams, kinematic: np.ndarray):
    """The four tyres' (longitudinal, lateral, vertical) forces, rows (LF, RF, LR, RR) × N, and the
    suspension's travel and its rate at each corner."""
    delta, v_x, r, v_y = x[:, 2], x[:, 3], x[:, 5], x[:, 10]
    half_f, half_r = 0.5 * q.T_f, 0.5 * q.T_r
    side = np.array([1.0, -1.0, 1.0, -1.0])[:, None]  # left +, right −
    front = np.array([1.0, 1.0, 0.0, 0.0])[:, None]
    axle_roll = np.stack([x[:, 13], x[:, 13], x[:, 18], x[:, 18]])
    axle_z = np.stack([x[:, 16], x[:, 16], x[:, 21], x[:, 21]])
    half = np.array([half_f, half_f, half_r, half_r])[:, None]
    f_z = (axle_z + p.R_w * (np.cos(axle_roll) - 1) - side * half * np.sin(axle_roll)) * q.K_zt
    cos_d, sin_d = np.cos(delta), np.sin(delta)
    along = v_x + side * half * r
    rolling = np.where(front > 0, along * cos_d + (v_y + p.a * r) * sin_d, along)
    rolling = np.maximum(rolling, 0.0)  # negative wheel spin forbidden
    omega = x[:, 23:27].T
    # the library divides by the rolling speed: where that is 0 it raises, here the slip is 1 − R_w ω
    slip = np.where(kinematic, 0.0, 1 - p.R_w * omega / np.where(rolling > 0, rolling, 1.0))
    lever = np.stack(
        [p.a * r - x[:, 14] * (p.R_w - x[:, 16])] * 2 + [-p.b * r - x[:, 19] * (p.R_w - x[:, 21])] * 2
    )
    safe = np.where(kinematic, 1.0, along)
    alpha = np.where(kinematic, 0.0, np.arctan((v_y + lever) / safe) - front * delta)
    roll, pitch = x[:, 6], x[:, 8]
    unsprung_z = np.where(front > 0, x[:, 16], x[:, 21])
    arm = np.array([p.a, p.a, -p.b, -p.b])[:, None]
    z_s = (p.h_s - p.R_w + unsprung_z - x[:, 11]) / np.cos(roll) - p.h_s + p.R_w + arm * pitch
    z_s = z_s + side * half * (roll - axle_roll)
    axle_roll_rate = np.stack([x[:, 14], x[:, 14], x[:, 19], x[:, 19]])
    unsprung_vz = np.where(front > 0, x[:, 17], x[:, 22])
    dz_s = unsprung_vz - x[:, 12] + arm * x[:, 9] + side * half * (x[:, 7] - axle_roll_rate)
    d_cam = np.array([q.D_f, q.D_f, q.D_r, q.D_r])[:, None]
    e_cam = np.array([q.E_f, q.E_f, q.E_r, q.E_r])[:, None]
    gamma = roll + side * (d_cam * z_s + e_cam * z_s**2)
    t = p.tire
    f0_x = _longitudinal(slip, gamma, f_z, t)
    f0_y, mu = _lateral(alpha, gamma, f_z, t)
    f_x = longitudinal_combined(slip, alpha, f0_x, t)
    f_y = _lateral_combined(slip, alpha, gamma, mu, f_z, f0_y, t)
    return f_x, f_y, f_z, z_s, dz_s


def _joint_and_spring_forces(x: np.ndarray, z_s, dz_s, p: CarParams, q: BodyParams):
    """The compliant joints' lateral forces (front, rear) and the four suspension forces (LF, RF, LR,
    RR; bump stops, squat and lift neglected, as in the library)."""
    roll, cos_roll, sin_roll = x[:, 6], np.cos(x[:, 6]), np.sin(x[:, 6])
    forces = []
    for z_u, vz_u, roll_u, rate_u, vy_u, deflection, lever, h in (
        (x[:, 16], x[:, 17], x[:, 13], x[:, 14], x[:, 15], x[:, 27], p.a, q.h_raf),
        (x[:, 21], x[:, 22], x[:, 18], x[:, 19], x[:, 20], x[:, 28], -p.b, q.h_rar),
    ):
        dz = p.h_s - p.R_w + z_u - x[:, 11]
        joint = dz * sin_roll - deflection * cos_roll - (h - p.R_w) * np.sin(roll - roll_u)
        joint_rate = (
            (dz * cos_roll + deflection * sin_roll) * x[:, 7] + (vz_u - x[:, 12]) * sin_roll
            - (x[:, 10] + lever * x[:, 5] - vy_u) * cos_roll
            - (h - p.R_w) * np.cos(roll - roll_u) * (x[:, 7] - rate_u)
        )  # fmt: skip
        forces.append(joint * q.K_ras + joint_rate * q.K_rad)
    static = np.array([p.b, p.b, p.a, p.a])[:, None] * q.m_s * G / (2 * (p.a + p.b))
    spring = np.array([q.K_sf, q.K_sf, q.K_sr, q.K_sr])[:, None]
    damper = np.array([q.K_sdf, q.K_sdf, q.K_sdr, q.K_sdr])[:, None]
    bar = np.array([q.K_tsf / q.T_f, -q.K_tsf / q.T_f, q.K_tsr / q.T_r, -q.K_tsr / q.T_r])[:, None]
    twist = np.stack([roll - x[:, 13], roll - x[:, 13], roll - x[:, 18], roll - x[:, 18]])
    return forces, static - z_s * spring - dz_s * damper + twist * bar


def _body_sums(x: np.ndarray, f_x, f_y, f_z, joints, springs, p: CarParams, q: BodyParams) -> dict:
    """The forces and moments on the sprung mass and the two unsprung axles (the library's sums)."""
    (fx_lf, fx_rf, fx_lr, fx_rr), (fy_lf, fy_rf, fy_lr, fy_rr), (f_zlf, f_zrf, f_zlr, f_zrr) = f_x, f_y, f_z
    (f_raf, f_rar), (f_slf, f_srf, f_slr, f_srr) = joints, springs
    cos_d, sin_d, cos_roll, sin_roll = np.cos(x[:, 2]), np.sin(x[:, 2]), np.cos(x[:, 6]), np.sin(x[:, 6])
    fx_f, fy_f, all_springs = fx_lf + fx_rf, fy_lf + fy_rf, f_slf + f_slr + f_srf + f_srr
    roll_f, roll_r, half_f, half_r = x[:, 13], x[:, 18], 0.5 * q.T_f, 0.5 * q.T_r
    return {
        "x": fx_lr + fx_rr + fx_f * cos_d - fy_f * sin_d,
        "n": fy_f * p.a * cos_d + fx_f * p.a * sin_d + (fy_rf - fy_lf) * half_f * sin_d
        + (fx_lf - fx_rf) * half_f * cos_d + (fx_lr - fx_rr) * half_r - (fy_lr + fy_rr) * p.b,
        "y_s": (f_raf + f_rar) * cos_roll + all_springs * sin_roll,
        "l": half_f * f_slf + half_r * f_slr - half_f * f_srf - half_r * f_srr
        - f_raf / cos_roll * (p.h_s - x[:, 11] - p.R_w + x[:, 16] - (q.h_raf - p.R_w) * np.cos(roll_f))
        - f_rar / cos_roll * (p.h_s - x[:, 11] - p.R_w + x[:, 21] - (q.h_rar - p.R_w) * np.cos(roll_r)),
        "z_s": all_springs * cos_roll - (f_raf + f_rar) * sin_roll,
        "m_s": p.a * (f_slf + f_srf) - p.b * (f_slr + f_srr)
        + (fx_f * cos_d - fy_f * sin_d + fx_lr + fx_rr) * (p.h_s - x[:, 11]),
        "l_uf": half_f * f_srf - half_f * f_slf - f_raf * (q.h_raf - p.R_w)
        + f_zlf * (p.R_w * np.sin(roll_f) + half_f * np.cos(roll_f) - q.K_lt * fy_lf)
        - f_zrf * (-p.R_w * np.sin(roll_f) + half_f * np.cos(roll_f) + q.K_lt * fy_rf)
        - (fy_f * cos_d + fx_f * sin_d) * (p.R_w - x[:, 16]),
        "l_ur": half_r * f_srr - half_r * f_slr - f_rar * (q.h_rar - p.R_w)
        + f_zlr * (p.R_w * np.sin(roll_r) + half_r * np.cos(roll_r) - q.K_lt * fy_lr)
        - f_zrr * (-p.R_w * np.sin(roll_r) + half_r * np.cos(roll_r) + q.K_lt * fy_rr)
        - (fy_lr + fy_rr) * (p.R_w - x[:, 21]),
        "z_uf": f_zlf + f_zrf + f_raf * sin_roll - (f_slf + f_srf) * cos_roll,
        "z_ur": f_zlr + f_zrr + f_rar * sin_roll - (f_slr + f_srr) * cos_roll,
        "y_uf": fy_f * cos_d + fx_f * sin_d - f_raf * cos_roll - (f_slf + f_srf) * sin_roll,
        "y_ur": fy_lr + fy_rr - f_rar * cos_roll - (f_slr + f_srr) * sin_roll,
    }  # fmt: skip


def _planar(x, rate, accel, sums: dict, kinematic, p: CarParams, q: BodyParams) -> list[np.ndarray]:
    """ẋ, ẏ, δ̇, v̇_x, ψ̇, ṙ: the dynamic model, or the kinematic one (about the centre of gravity)
    below :data:`V_KINEMATIC`, as the library switches (its kinematic yaw uses the roll angle, x[6])."""
    delta, v_x, psi, r, v_y = x[:, 2], x[:, 3], x[:, 4], x[:, 5], x[:, 10]
    cos_d, tan_d, cos_roll, sin_roll = np.cos(delta), np.tan(delta), np.cos(x[:, 6]), np.sin(x[:, 6])
    wheelbase = p.a + p.b
    beta = np.where(kinematic, 0.0, np.arctan(v_y / np.where(kinematic, 1.0, v_x)))
    speed = np.sqrt(v_x**2 + v_y**2)
    dynamic = [
        np.cos(beta + psi) * speed, np.sin(beta + psi) * speed, rate, sums["x"] / p.m + r * v_y, r,
        (sums["n"] + q.I_xz_s / q.I_Phi_s * sums["l"]) / (p.I_z - q.I_xz_s**2 / q.I_Phi_s),
    ]  # fmt: skip
    beta_ks = np.arctan(tan_d * p.b / wheelbase)
    d_beta_ks = (p.b * rate) / (wheelbase * cos_d**2 * (1 + (tan_d**2 * p.b / wheelbase) ** 2))
    dd_psi_ks = (
        accel * cos_roll * tan_d - v_x * sin_roll * d_beta_ks * tan_d + v_x * cos_roll * rate / cos_d**2
    )
    kinematic_rates = [
        v_x * np.cos(beta_ks + psi), v_x * np.sin(beta_ks + psi), rate, accel,
        v_x * np.cos(beta_ks) * tan_d / wheelbase, dd_psi_ks / wheelbase,
    ]  # fmt: skip
    return [np.where(kinematic, k, d) for k, d in zip(kinematic_rates, dynamic, strict=True)]


def _wheel_rates(x: np.ndarray, accel, f_x, p: CarParams) -> np.ndarray:
    """The four wheels' angular accelerations: the drive and brake torques (split by T_se, T_sb)
    against the tyres' longitudinal forces; none for a wheel turning backwards."""
    torque = p.m * p.R_w * accel
    brake, engine = np.where(accel > 0, 0.0, torque), np.where(accel > 0, torque, 0.0)
    drive_f = 0.5 * p.T_sb * brake + 0.5 * p.T_se * engine
    drive_r = 0.5 * (1 - p.T_sb) * brake + 0.5 * (1 - p.T_se) * engine
    wheels = np.stack([drive_f, drive_f, drive_r, drive_r]) - p.R_w * f_x
    return np.where(x[:, 23:27].T < 0, 0.0, wheels / p.I_y_w)


def derivative(x: np.ndarray, u: np.ndarray, p: CarParams, q: BodyParams) -> np.ndarray:
    """ẋ of the multi-body model for rows of states ``x`` (N, 29) and inputs ``u`` (N, 2):
    ``vehicle_dynamics_mb`` for each row (its in-place clamp of backward-turning wheels aside)."""
    x = np.asarray(x, dtype=float)
    rate, accel = held_inputs(x, np.asarray(u, dtype=float), p)
    kinematic = np.abs(x[:, 3]) < V_KINEMATIC
    f_x, f_y, f_z, z_s, dz_s = _tyre_forces(x, p, q, kinematic)
    joints, springs = _joint_and_spring_forces(x, z_s, dz_s, p, q)
    sums = _body_sums(x, f_x, f_y, f_z, joints, springs, p, q)
    yaw_v = x[:, 5] * x[:, 3]
    return np.column_stack(
        [
            *_planar(x, rate, accel, sums, kinematic, p, q),
            x[:, 7],
            (q.I_xz_s / p.I_z * sums["n"] + sums["l"]) / (q.I_Phi_s - q.I_xz_s**2 / p.I_z),
            x[:, 9],
            sums["m_s"] / q.I_y_s,
            sums["y_s"] / q.m_s - yaw_v,
            x[:, 12],
            G - sums["z_s"] / q.m_s,
            x[:, 14],
            sums["l_uf"] / q.I_uf,
            sums["y_uf"] / q.m_uf - yaw_v,
            x[:, 17],
            G - sums["z_uf"] / q.m_uf,
            x[:, 19],
            sums["l_ur"] / q.I_ur,
            sums["y_ur"] / q.m_ur - yaw_v,
            x[:, 22],
            G - sums["z_ur"] / q.m_ur,
            _wheel_rates(x, accel, f_x, p).T,
            x[:, 10] + p.a * x[:, 5] - x[:, 15],  # the compliant joints' sideways deflection rates
            x[:, 10] - p.b * x[:, 5] - x[:, 20],
        ]
    )


def initial_state(start: np.ndarray, vehicle_id: int = 2) -> np.ndarray:
    """29-state rows from rows of (x, y, δ, v, ψ, ψ̇, β): the library's ``init_mb`` (the suspension at
    rest under the car's weight, the wheels rolling)."""
    from vehiclemodels.init_mb import init_mb
    from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

    p = setup_vehicle_parameters(vehicle_id=vehicle_id)
    return np.array([init_mb(list(map(float, row)), p) for row in np.atleast_2d(start)])


def rk4_step(x: np.ndarray, u: np.ndarray, p: CarParams, q: BodyParams, dt: float) -> np.ndarray:
    """One RK4 step of ``dt`` seconds with ``u`` held (the single-track's :func:`rk4`)."""
    return rk4(lambda s: derivative(s, u, p, q), x, dt, slice(23, 27))


def step(x: np.ndarray, u: np.ndarray, p: CarParams, q: BodyParams, dt: float) -> np.ndarray:
    """The state ``dt`` seconds on with ``u`` held, in RK4 steps of at most the single-track's SUBSTEP."""
    n = substeps(dt)
    for _ in range(n):
        x = rk4_step(x, u, p, q, dt / n)
    return x


__all__ = ["STATE", "BodyParams", "body_params", "car_params", "derivative", "initial_state", "step"]
