"""From one episode's raw signals to the LFBL quantities, through the vehicle geometry.

The state x = (p_x, p_y, ψ, V, β) is taken at the reference point, which lies ``sensor_x`` behind
the measured point along the car. With the body-frame velocity (v_x, v_y) and the yaw rate r measured
there, the reference point's body velocity is (v_x, v_y − r·sensor_x), so V is its norm (negative
when reversing), β = atan(v_y' / v_x') its slip angle and ẏ its world velocity. The input u = (a, β̇):
a is the commanded acceleration, and β̇ the forward difference (β_{k+1} − β_k)/Δt of the slip angle
the steering command asks for, β = atan(l_r / (l_f + l_r) · tan δ): the plant holds u over a step, so
the forward difference is the held rate. The virtual input v is the nominal model's output
acceleration for the applied u, v = b_m(x) + A_m(x)·u, so every learner runs on an imported log as on
a simulated one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from collectors.control.controller import decoupling_matrix, drift, guarded_speed
from collectors.plants.bicycle import BicycleParams
from collectors.recorded.align import derivative, smooth
from collectors.recorded.mapping import EXTRAS, STATES, ImportMap

SMOOTHED = (*STATES, "steering")
"""The signals ``align.smooth`` filters: the measured states and the steering angle (pedals and the
acceleration command are the inputs as sent)."""


@dataclass
class EpisodeSignals:
    """One episode in LFBL terms: M grid times of state and outputs, M − 1 steps of input."""

    x: np.ndarray
    y: np.ndarray
    ydot: np.ndarray
    u: np.ndarray
    v: np.ndarray
    speed_guard: np.ndarray
    measured: dict[str, np.ndarray]
    """the step's ``measured`` group, M − 1 values per field (lfbl_data.schema.MEASURED)"""


def body_velocity(values: dict[str, np.ndarray], frame: str) -> tuple[np.ndarray, np.ndarray]:
    """The measured point's (forward, left) velocity."""
    vx = values["velocity_x"]
    vy = values.get("velocity_y", np.zeros_like(vx))
    if frame == "world":
        c, s = np.cos(values["heading"]), np.sin(values["heading"])
        return c * vx + s * vy, -s * vx + c * vy
    return vx, vy


def measured_speed(values: dict[str, np.ndarray], frame: str) -> np.ndarray:
    """The measured point's speed, negative when reversing (to cut episodes where the car stands)."""
    forward, left = body_velocity(values, frame)
    return np.sign(forward) * np.hypot(forward, left)


def slip_angle_of_steering(delta: np.ndarray, model: BicycleParams) -> np.ndarray:
    """β = atan(l_r / (l_f + l_r) · tan δ): the kinematic bicycle's slip angle for a steering angle."""
    return np.arctan(model.l_r / (model.l_f + model.l_r) * np.tan(delta))


def episode_signals(
    values: dict[str, np.ndarray], accel: np.ndarray, mapping: ImportMap, model: BicycleParams
) -> EpisodeSignals:
    """The LFBL quantities of one episode (``values``: its grid slice; ``accel``: a per grid time)."""
    dt = 1.0 / mapping.align.rate
    window = mapping.align.smooth
    values = {name: smooth(v, window) if name in SMOOTHED else v for name, v in values.items()}
    psi = values["heading"]
    yaw_rate = values["yaw_rate"] if "yaw_rate" in values else derivative(psi, dt)
    forward, left = body_velocity(values, mapping.signals.velocity_frame)
    d = mapping.vehicle.sensor_x
    left = left - yaw_rate * d
    c, s = np.cos(psi), np.sin(psi)
    position = np.stack([values["position_x"] - d * c, values["position_y"] - d * s], axis=-1)
    speed = np.sign(forward) * np.hypot(forward, left)
    beta_cmd = slip_angle_of_steering(values["steering"], model)
    if mapping.beta == "steering":
        beta = beta_cmd
    else:
        beta = np.arctan(left / np.where(forward == 0, np.inf, forward))
    wrapped = np.mod(psi + np.pi, 2 * np.pi) - np.pi
    x = np.stack([position[:, 0], position[:, 1], wrapped, speed, beta], axis=-1)
    ydot = np.stack([c * forward - s * left, s * forward + c * left], axis=-1)
    u = np.stack([accel[:-1], np.diff(beta_cmd) / dt], axis=-1)
    steps = x[:-1]
    v = drift(steps, model) + np.einsum("nij,nj->ni", decoupling_matrix(steps, model), u)
    guard = guarded_speed(steps[:, 3], mapping.speed_floor)[1]
    previous = np.concatenate([u[:1], u[:-1]])
    measured = {
        "yaw_rate": yaw_rate,
        "lateral_velocity": left,
        "beta_velocity": np.arctan(left / np.where(forward == 0, np.inf, forward)),
        "beta_steering": beta_cmd,
        "steering": values["steering"],
        "prev_accel": previous[:, 0],
        "prev_slip_rate": previous[:, 1],
        **{name: values[name] for name in EXTRAS if name in values},
    }
    measured = {name: value[: len(u)] for name, value in measured.items()}
    return EpisodeSignals(x=x, y=position, ydot=ydot, u=u, v=v, speed_guard=guard, measured=measured)
