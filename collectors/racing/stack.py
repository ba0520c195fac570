"""The full LFBL stack on CarRacing (E3): track → plan → track the plan → linearize → steer and pedal.

Per step, from the car's measured position and velocity:

1. Reference: the line whose speed profile laps fastest (:mod:`collectors.racing.fastest_line`; or the
   minimum-curvature racing line, or the centreline), driven at a speed profile that keeps the
   lateral acceleration V²κ under ``lateral_limit`` and the longitudinal one under
   ``accel_limit``/``brake_limit``, each a function of speed (forward and backward passes around the
   closed track), advanced in time from the car's progress along the track.
2. Plan: every ``replan_every`` steps the receding-horizon planner (the constrained DLQR QP of
   :mod:`collectors.control.planner`) plans ξ_ref, v_ref over ``horizon`` steps from the measured ξ to the
   reference's state at the horizon, through the reference's positions (within a tolerance) with
   ‖v‖₂ ≤ ``v_max`` (the friction circle; a box ‖v‖∞ ≤ ``v_max`` with ``v_norm = "inf"``), at least
   energy and near the reference's whole trajectory (``reference_weight``).
3. Track: v = v_ref − K (ξ − ξ_ref), K the CARE gain, scaled back within the friction circle.
4. Linearize: the feedback-linearizing controller of the bicycle model with CarRacing's measured
   geometry (l_r, l_f; plus a learned correction) gives u = (a, β̇) for the state (p, θ − β, V, β),
   with θ the measured direction of travel and β the slip the steering commands; the speed-up a is
   held to what the rear tyres can take (``traction``).
5. Steer: β is integrated (clamped to what the steering range allows) and mapped to the front wheel
   angle δ_f = atan((l_f + l_r)/l_r · tan β), then to CarRacing's steer = −δ_f (its wheels' target
   angle in radians).
6. Pedal: the preprocessing net (a torch.export file from ``lfbl-learn preprocess``) maps (a, V) to
   (gas, brake).
7. Recover: when the car spins (|β| over ``spin_slip``) or faces away from the track ahead, planning
   stops: brake with the wheels straight, steer back toward the track, replan once aligned.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from collectors.control.controller import LinearizingController, clip_input
from collectors.control.planner import (
    PlanInfeasible,
    Planner,
    PlannerConfig,
    Waypoint,
    tracker_gain,
)
from collectors.plants.bicycle import BicycleParams, steering_angle
from collectors.plants.carracing import CARRACING_MODEL, GEOMETRY, heading_error, steer_of_wheel_angle
from collectors.racing.reference import TrackReference
from collectors.racing.stack_config import StackConfig, interp_scalar, limit_knots


def slip_of_steering(delta: np.ndarray, p: BicycleParams) -> np.ndarray:
    """β = atan(l_r/(l_f + l_r) · tan δ_f), the inverse of
    :func:`collectors.plants.bicycle.steering_angle`."""
    return np.arctan(p.l_r / (p.l_f + p.l_r) * np.tan(delta))


def steer_command(beta: float, p: BicycleParams = CARRACING_MODEL) -> float:
    """CarRacing's steer for slip β (a negative steer turns left, where β > 0)."""
    return steer_of_wheel_angle(float(steering_angle(np.asarray(beta), p)))


BETA_MAX = float(slip_of_steering(np.asarray(GEOMETRY.steer_max), CARRACING_MODEL))
"""The largest slip the steering range gives (δ_f = steer_max)."""


def within_bound(v: np.ndarray, bound: float, norm: Literal["inf", "2"]) -> np.ndarray:
    """v scaled onto the disc ‖v‖₂ ≤ bound (norm "2": its direction kept), or clipped per axis
    (norm "inf")."""
    if norm == "inf":
        return np.clip(v, -bound, bound)
    size = float(np.linalg.norm(v))
    return v if size <= bound else v * (bound / size)


@dataclass
class DriverStep:
    """What a CarRacing driver computed at one step: the command sent and the state logged, and, for
    the stack, what the linearizing controller did on the way (None for drivers without one: the log
    then holds zeros, and NaN for the references)."""

    command: np.ndarray
    """(steer, gas, brake)"""
    state: np.ndarray
    """the x logged: the model's state (p, θ − β, V, β) for the stack, the car's for the others"""
    u: np.ndarray | None = None
    """the input applied, after exploration and clipping"""
    u_cmd: np.ndarray | None = None
    v: np.ndarray | None = None
    xi_ref: np.ndarray | None = None
    v_ref: np.ndarray | None = None
    clipped: bool = False
    speed_guard: bool = False
    recovering: bool = False
    """the stack was recovering from a spin (steering back to the road, not following a plan)"""

    def logged(self) -> dict[str, np.ndarray | bool]:
        """The fields the log records, by their log names (command, u, u_cmd, v, references, flags)."""
        fields = {"command": self.command, "clipped": self.clipped, "speed_guard": self.speed_guard}
        fields["recovering"] = self.recovering
        optional = {"u": self.u, "u_cmd": self.u_cmd, "v": self.v, "xi_ref": self.xi_ref, "v_ref": self.v_ref}
        return fields | {name: value for name, value in optional.items() if value is not None}


LOST = 1.2
"""Heading error [rad] to the track ahead beyond which the car is lost (it faces away from the road
ahead, e.g. after a spin) and the stack recovers (with ``spin_slip`` > 0)."""


class CarRacingStack:
    """The E3 stack as a policy: :meth:`reset` with the episode's track, then :meth:`__call__` per
    step with the car's state; it returns the command and records what it computed on the way."""

    def __init__(
        self,
        config: StackConfig,
        pedal_map: Callable[[np.ndarray], np.ndarray],
        controller: LinearizingController | None = None,
    ) -> None:
        self.config = config
        self.pedal_map = pedal_map
        self.controller = controller or LinearizingController(CARRACING_MODEL, config.controller)
        plans = PlannerConfig(
            waypoint_tolerance=config.waypoint_tolerance, reference_weight=config.reference_weight
        )
        bounded = dataclasses.replace(plans, v_max=config.v_max, v_norm=config.v_norm)
        self.planner = Planner(bounded, GEOMETRY.dt, config.horizon)
        self.unbounded = Planner(plans, GEOMETRY.dt, config.horizon)
        self.gain = tracker_gain(config.tracker)
        self.failed_plans = 0

    def reset(self, centerline: np.ndarray) -> None:
        self.reference = TrackReference(centerline, self.config)
        self.beta = 0.0
        self.k = 0
        self.plan_xi: np.ndarray | None = None
        self.plan_v: np.ndarray | None = None
        self.plan_start = 0
        self.failed_plans = 0
        self.recovering = False
        self.recoveries = 0
        self.last_velocity: tuple[float, float] | None = None

    def _replan(self, xi: np.ndarray, position: np.ndarray, speed: float) -> None:
        c = self.config
        s = self.reference.progress(position)
        ahead = self.reference.states(s, speed, c.horizon, GEOMETRY.dt, c)
        waypoints = tuple(
            Waypoint(step, (ahead[step, 0], ahead[step, 2]))
            for step in range(c.waypoint_every, c.horizon, c.waypoint_every)
        )
        try:
            plan = self.planner.plan(xi, ahead[-1], waypoints, explain=False, reference=ahead)
        except PlanInfeasible:  # the bound cannot be met from here: plan without it (always feasible)
            self.failed_plans += 1
            plan = self.unbounded.plan(xi, ahead[-1], waypoints, reference=ahead)
        self.plan_xi, self.plan_v = plan.xi, plan.v
        self.plan_start = self.k

    def _recovering(self, x: np.ndarray) -> bool:
        """Whether this step belongs to a recovery: one starts when the car spins (|β| over
        ``spin_slip`` while moving) or faces away from the track ahead (over ``LOST``), and ends when
        the car points along the track ahead again."""
        c = self.config
        spinning = abs(x[4]) > c.spin_slip and x[3] > c.heading_speed
        lost = abs(self._track_error(x)) > LOST  # facing away from the track ahead (after a spin)
        if not self.recovering and c.spin_slip > 0 and (spinning or lost):
            self.recovering, self.recoveries = True, self.recoveries + 1
        elif self.recovering and abs(x[4]) < 0.2 and abs(self._track_error(x)) < 0.3:
            self.recovering, self.plan_xi, self.beta = False, None, 0.0  # replan from here, wheels straight
        return self.recovering

    def _engine_limit(self, x: np.ndarray, ydot: np.ndarray) -> float:
        """The speed-up the rear tyres can take now (``traction``): the engine's at this speed on the
        friction circle left by the lateral acceleration measured over the last step."""
        c, (vx, vy) = self.config, (float(ydot[0]), float(ydot[1]))
        last, self.last_velocity = self.last_velocity, (vx, vy)
        engine = interp_scalar(float(x[3]), *limit_knots(c.accel_limit))  # plain floats: this runs every step
        if last is None:
            return engine
        ax, ay = (vx - last[0]) / GEOMETRY.dt, (vy - last[1]) / GEOMETRY.dt
        lateral = abs(ax * vy - ay * vx) / max(math.hypot(vx, vy), 1e-6)
        used = min(lateral / interp_scalar(float(x[3]), *limit_knots(c.lateral_limit)), 1.0)
        return engine * math.sqrt(1.0 - used * used)

    def _track_error(self, x: np.ndarray) -> float:
        """The heading error [rad] to the centreline point a car length and a half ahead."""
        return heading_error(self.reference.points, x, 3)

    def _recover(self, x: np.ndarray, xi: np.ndarray) -> DriverStep:
        """One recovery step: brake (wheels straight) while fast or sliding, then steer toward the
        track ahead at ``recover_speed``. Logged with u = v = 0 and the reference at the car."""
        c = self.config
        sliding = x[3] > c.recover_speed and abs(x[4]) > 0.3
        steer = 0.0 if sliding else float(np.clip(-2.0 * self._track_error(x), -1.0, 1.0))
        pedal = -0.8 if sliding else float(np.clip(0.1 * (c.recover_speed - x[3]), -0.8, 0.5))
        self.k += 1
        self.last_velocity = None  # the traction limit measures afresh once planning resumes
        return DriverStep(
            command=np.array([steer, max(pedal, 0.0), max(-pedal, 0.0)]),
            state=self.model_state(x, np.array([xi[1], xi[3]])),
            u=np.zeros(2),
            u_cmd=np.zeros(2),
            v=np.zeros(2),
            xi_ref=xi,
            v_ref=np.zeros(2),
            recovering=True,
        )

    def model_state(self, x: np.ndarray, ydot: np.ndarray) -> np.ndarray:
        """The state the bicycle model is evaluated at: (p, θ − β, V, β) with θ the measured direction
        of travel and β the slip the steering commands (the car's own heading, which tyre slip
        turns away from θ − β, is not what the kinematic model's β̇ acts on)."""
        # Below walking pace the velocity's direction is noise (and backwards after a spin): take the
        # nose's, so that a forward reference asks for gas rather than braking at rest for ever.
        theta = math.atan2(ydot[1], ydot[0]) if x[3] > self.config.heading_speed else x[2] + self.beta
        return np.array([x[0], x[1], theta - self.beta, x[3], self.beta])

    def __call__(
        self,
        x: np.ndarray,
        ydot: np.ndarray,
        v_noise: np.ndarray | None = None,
        u_noise: np.ndarray | None = None,
        lag: np.ndarray | None = None,
    ) -> DriverStep:
        """One step: x the car's (p_x, p_y, ψ, V, β) and ẏ its velocity; exploration adds ``v_noise``
        to v and ``u_noise`` to the law's u; ``lag`` (:func:`collectors.plants.carracing.lag_state`) goes to
        the law after the model state, for corrections that take lag features. Returns the command,
        the model state and what the controller computed."""
        c = self.config
        xi = np.array([x[0], ydot[0], x[1], ydot[1]])
        if self._recovering(x):
            return self._recover(x, xi)
        if self.plan_xi is None or self.k - self.plan_start >= c.replan_every:
            self._replan(xi, x[:2], float(x[3]))
        i = min(self.k - self.plan_start, len(self.plan_v) - 1)
        xi_ref, v_ref = self.plan_xi[i], self.plan_v[i]
        v = v_ref - self.gain @ (xi - xi_ref)
        if c.saturate:
            v = within_bound(v, c.v_max, c.v_norm)
        if v_noise is not None:
            v = v + v_noise
        state = self.model_state(x, ydot)
        seen = state if lag is None else np.concatenate([state, lag])
        out = self.controller(seen[None], v[None])
        wanted = out.u_cmd if u_noise is None else out.u_cmd + u_noise
        beta_max = min(c.controller.beta_max, BETA_MAX)
        u, clipped = clip_input(wanted, state[None], c.limits, beta_max, GEOMETRY.dt)
        u_cmd, u = out.u_cmd[0], u[0]
        if c.traction and u[0] > (engine := self._engine_limit(x, ydot)):
            u[0], clipped[0] = engine, True
        if x[3] < c.heading_speed and u[0] < 0:
            # At rest facing away from the plan (after a spin): CarRacing has no reverse, so braking
            # would hold the car there; drive forward instead while β̇ turns it round.
            u[0] = c.recovery_accel
        self.beta = float(np.clip(self.beta + u[1] * GEOMETRY.dt, -beta_max, beta_max))
        gas, brake = np.asarray(self.pedal_map(np.array([[u[0], x[3]]], dtype=np.float32)))[0].tolist()
        self.k += 1
        return DriverStep(
            command=np.array([steer_command(self.beta + c.steer_lead * u[1]), gas, brake]),
            state=state,
            u=u,
            u_cmd=u_cmd,
            v=v,
            xi_ref=xi_ref,
            v_ref=v_ref,
            clipped=bool(clipped[0]),
            speed_guard=bool(out.speed_guard[0]),
        )
