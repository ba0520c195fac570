"""The full LFBL stack on CarRacing (E3): track → plan → track the plan → linearize → steer and pedal.

Per step, from the car's measured position and velocity:

1. Reference: the line whose speed profile laps fastest (:mod:`collectors.fastest_line`; or the
   minimum-curvature racing line, or the centreline), driven at a speed profile that keeps the
   lateral acceleration V²κ under ``lateral_limit`` and the longitudinal one under
   ``accel_limit``/``brake_limit``, each a function of speed (forward and backward passes around the
   closed track), advanced in time from the car's progress along the track.
2. Plan: every ``replan_every`` steps the receding-horizon planner (the constrained DLQR QP of
   :mod:`collectors.planner`) plans ξ_ref, v_ref over ``horizon`` steps from the measured ξ to the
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
6. Pedal: the preprocessing net (a TorchScript file from ``lfbl-learn preprocess``) maps (a, V) to
   (gas, brake).
7. Recover: when the car spins (|β| over ``spin_slip``) or faces away from the track ahead, planning
   stops: brake with the wheels straight, steer back toward the track, replan once aligned.
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np

from collectors.bicycle import BicycleParams, InputLimits, steering_angle
from collectors.carracing import CARRACING_MODEL, GEOMETRY, heading_error, steer_of_wheel_angle
from collectors.controller import ControllerConfig, LinearizingController, clip_input
from collectors.corrections import load_policy
from collectors.fastest_line import FastestLineConfig, fastest_offsets
from collectors.planner import PlanInfeasible, Planner, PlannerConfig, TrackerConfig, Waypoint, tracker_gain
from collectors.racing_line import normals, racing_line
from lfbl_data.config import ConfigError, Domain
from lfbl_data.errors import LfblError, first_line


class PedalMapError(LfblError):
    """The preprocessing net's file is missing or is not a (a, V) → (gas, brake) TorchScript model."""


def slip_of_steering(delta: np.ndarray, p: BicycleParams) -> np.ndarray:
    """β = atan(l_r/(l_f + l_r) · tan δ_f), the inverse of :func:`collectors.bicycle.steering_angle`."""
    return np.arctan(p.l_r / (p.l_f + p.l_r) * np.tan(delta))


def steer_command(beta: float, p: BicycleParams = CARRACING_MODEL) -> float:
    """CarRacing's steer for slip β (a negative steer turns left, where β > 0)."""
    return steer_of_wheel_angle(float(steering_angle(np.asarray(beta), p)))


BETA_MAX = float(slip_of_steering(np.asarray(GEOMETRY.steer_max), CARRACING_MODEL))
"""The largest slip the steering range gives (δ_f = steer_max)."""


@dataclass(frozen=True)
class StackConfig:
    """The CarRacing stack's reference, planner, tracker and limits (Box2D units and seconds)."""

    top_speed: Annotated[float, Domain(gt=0, le=1e3)] = 100.0
    """the speed profile's cap [units/s]: the car's measured top speed (100), which it approaches
    only slowly (``accel_limit``); at 95 with a constant speed-up limit of 45 the profile asked
    for more than the engine gives above 80 (the preprocessing net must have seen such speeds:
    make e3 trains it on holds that speed up on average)"""
    accel_limit: tuple[tuple[float, float], ...] = (
        (0.0, 43.8),
        (80.0, 43.8),
        (82.5, 39.4),
        (87.5, 29.8),
        (92.5, 28.3),
        (97.5, 21.7),
    )
    """the largest speed-up the speed profile asks for, as a function of speed: (speed [units/s],
    limit [units/s²]) knots, linear between them and flat beyond (one knot: a constant). The default
    is the car's full-gas acceleration in 5-unit speed bands (``python -m collectors.carracing_limits``;
    a constant 45 asked for more than the engine gives above 80)"""
    brake_limit: tuple[tuple[float, float], ...] = ((0.0, 150.0),)
    """the largest slow-down the speed profile asks for, as ``accel_limit``: a constant 150, what the
    brakes give at 0.6 (``python -m collectors.carracing_limits``), the top of the range the
    preprocessing net is trained on. It needs a net fitted at the stack's speeds (``make e3``'s
    ``pedal_holds`` step): a net fitted on hold-random logs alone, which seldom pass 70 units/s,
    under-brakes below 70 and over-brakes above 90, and held the stack to 80"""
    lateral_limit: tuple[tuple[float, float], ...] = (
        (30.0, 111.0),
        (40.0, 180.0),
        (50.0, 212.0),
        (60.0, 216.0),
        (90.0, 218.0),
    )
    """the largest V²κ the speed profile allows, as ``accel_limit``: the measured cornering grip (111 at
    30 units/s, where the steering lock limits it; 180 at 40, 212 at 50, 216–218 from 60 to 90).
    1.1× and 1.2× of it lapped faster on the tuning tracks and spun on validation tracks; a constant
    180 (the grip at 40) left 1.4 points a track on validation"""
    curvature_window: Annotated[int, Domain(ge=1, le=100)] = 3
    """curvature from the line's points this many tiles before and after"""
    line: Literal["centre", "racing", "fastest"] = "fastest"
    """the path the reference follows: the track's centreline, the minimum-curvature racing line
    within ``line_margin`` of the road's edges (:mod:`collectors.racing_line`), or the line whose
    speed profile laps fastest within the same margin (:mod:`collectors.fastest_line`, about a
    second per track; with ``traction`` it lapped 0.43 s faster than the racing line on the
    validation tracks, and without it spun on some)"""
    line_margin: Annotated[float, Domain(ge=0, le=100)] = 4.0
    """racing line: the car's centre stays this far inside the road's edge [units] (the car is about
    2.4 wide; the road's half width is 6.7, and a margin of that or more leaves the centreline)"""
    fastest: FastestLineConfig = FastestLineConfig()
    """the search for ``line = "fastest"``"""
    horizon: Annotated[int, Domain(ge=2, le=1000)] = 40
    """plan steps (40 at 50 FPS is 0.8 s)"""
    replan_every: Annotated[int, Domain(ge=1, le=1000)] = 5
    """steps between plans"""
    waypoint_every: Annotated[int, Domain(ge=1, le=1000)] = 10
    """plan steps between the reference positions the plan passes through"""
    waypoint_tolerance: Annotated[float, Domain(ge=0)] = 2.0
    """how far (per axis) the plan may pass from a reference position [units]"""
    reference_weight: Annotated[float, Domain(ge=0, le=1e9)] = 60.0
    """the plan's cost on ‖ξ_k − ξ_ref,k‖² against the reference at every plan step, beside the
    minimum-energy Σ‖v_k‖² (0: none). Without it the plan, held only within ``waypoint_tolerance``
    of the waypoints, slowed through each bend below the reference (it costs less lateral
    acceleration), and each replan's reference starts from the car's speed, so the car met the apex
    6 units/s below its profile; 60 and 100 lapped 0.3 s faster on the tuning and validation tracks
    (150 and above spun the car on tuning tracks, and 100 with a learned correction fitted at 0 on
    validation ones)"""
    v_max: Annotated[float, Domain(gt=0, le=1e4)] = 200.0
    """bound on ‖v‖ in the plan [units/s²], in the norm ``v_norm``: between the cornering grip at 40
    units/s (180) and at 60–90 (216–218); 200 lapped fastest of 180, 200 and 218 on the tuning
    tracks with the braking limit at 150"""
    v_norm: Literal["inf", "2"] = "2"
    """inf: a box on each axis of v; 2: the friction circle ‖v‖₂ ≤ v_max (v is the car's
    acceleration; ``python -m collectors.carracing_limits`` measures the grip it may use)"""
    steer_lead: Annotated[float, Domain(ge=0, le=1)] = 0.035
    """the steer command leads the model's slip β by this times β̇ [s]: CarRacing's steering joint
    follows its command with a lag (at most 3 rad/s), so a command at β itself turns in late; 0.035
    and 0.05 lapped faster than 0 on the tuning tracks (+0.39, +0.49), and 0.035 kept every wheel on
    the road on the validation tracks"""
    traction: bool = True
    """never ask for more speed-up than the rear tyres can take: the engine's at this speed
    (``accel_at``), shrunk on the friction circle by the lateral acceleration the car measured over
    the last step, accel_at(V)·√(1 − (a_lat/lateral_at(V))²). Asking for more spins the driven
    wheels, and at the cornering limit a rear-driven car then spins (on the fastest line 1 of 50
    validation tracks spun without it and 2 with the engine's curve alone; none with it). It holds
    u, the command, not v's along-track part: holding v let a learned correction ask the pedals for
    more (least squares added 4–6 units/s² where the car gives less than the model) and spun 2 of
    50 validation tracks (−2.6 points)"""
    friction_circle: bool = False
    """plan the speed profile on the tyres' friction circle: in a bend, speeding up and braking get
    only what cornering leaves, limit·√(1 − (V²κ/lateral(V))²) (:func:`grip_left`). Off: it lapped
    0.09 s slower on the tuning tracks (before ``reference_weight``); the report laps the circle's
    profile as the tighter bound (:func:`friction_circle_lap_time`)"""
    saturate: bool = True
    """scale the tracker's v back within the bound (‖v‖ ≤ v_max in ``v_norm``) before the law sees it:
    the feedback term and a fallback plan (when no plan meets the bound) may ask for more grip than
    the tyres have, and asking for it spins the car"""
    tracker: TrackerConfig = TrackerConfig()
    controller: ControllerConfig = ControllerConfig()
    """the V → 0 guard, and a slip limit (the steering range's β_max ≈ 0.20 rad applies too)"""
    heading_speed: Annotated[float, Domain(ge=0, le=100)] = 2.0
    """below this speed [units/s] the model's direction of travel is the nose's, not the velocity's"""
    recovery_accel: Annotated[float, Domain(ge=0, le=1e3)] = 20.0
    """the acceleration asked for at rest when the law asks to slow down [units/s²]"""
    spin_slip: Annotated[float, Domain(ge=0, lt=3.15)] = 0.6
    """|β| [rad] (nose against velocity) above which the car is spinning: the stack stops planning and
    recovers — brakes to ``recover_speed``, then steers back to the track ahead and replans once the
    car is aligned with it again (0: never)"""
    recover_speed: Annotated[float, Domain(gt=0, le=1e3)] = 15.0
    """the speed [units/s] a recovery brakes to and rejoins the track at"""
    limits: InputLimits = InputLimits(accel=200.0, slip_rate=3.0)
    """u is clipped to these before it is applied (|a| [units/s²]: the engine gives 44 and the brakes
    up to 219; the law's feedback asks beyond the profile's ``brake_limit``, and a clip at 120 cut
    braking at 150 short; |β̇| [rad/s]: CarRacing's steering joint turns at 3 rad/s at most)"""

    def __post_init__(self) -> None:
        for name in ("accel_limit", "brake_limit", "lateral_limit"):
            knots = getattr(self, name)
            speeds = [k[0] for k in knots if len(k) == 2]
            if (
                not knots
                or len(speeds) != len(knots)
                or speeds != sorted(set(speeds))
                or any(k[0] < 0 or k[1] <= 0 for k in knots)
            ):
                raise ConfigError(
                    f"stack.{name} needs [speed, limit] pairs in rising speed with limits above 0 (one pair "
                    f"for a constant, e.g. [[0, 80]]), got {[list(k) for k in knots]}"
                )

    def accel_at(self, speed):
        """The speed-up limit at ``speed`` [units/s²]."""
        return np.interp(speed, *_curve(self.accel_limit))

    def brake_at(self, speed):
        """The slow-down limit at ``speed`` [units/s²]."""
        return np.interp(speed, *_curve(self.brake_limit))

    def lateral_at(self, speed):
        """The cornering limit on V²κ at ``speed`` [units/s²]."""
        return np.interp(speed, *_curve(self.lateral_limit))


def curvature(points: np.ndarray, window: int) -> np.ndarray:
    """Signed curvature of a closed polyline at each point, from the circle through the points
    ``window`` before and after."""
    a, b, c = np.roll(points, window, axis=0), points, np.roll(points, -window, axis=0)
    ab, bc, ca = b - a, c - b, a - c
    cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
    lengths = np.linalg.norm(ab, axis=1) * np.linalg.norm(bc, axis=1) * np.linalg.norm(ca, axis=1)
    return 2.0 * cross / np.maximum(lengths, 1e-9)


def speed_profile(points: np.ndarray, config: StackConfig) -> np.ndarray:
    """The fastest speed at each centreline point that respects the lateral and longitudinal limits
    (a closed track: each pass runs twice around so the lap's start and end agree). With
    ``config.friction_circle`` a bend's cornering shares the tyres with speeding up and slowing down
    there: each longitudinal limit is shrunk by :func:`grip_left`."""
    kappa = np.maximum(np.abs(curvature(points, config.curvature_window)), 1e-9)
    speed = np.full(len(points), config.top_speed)
    for _ in range(30):  # V = √(lateral(V)/κ): a fixed point, reached from above (the limit rises with V)
        speed = np.minimum(config.top_speed, np.sqrt(config.lateral_at(speed) / kappa))
    step = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)  # point i → i+1
    share = functools.partial(grip_left, config=config) if config.friction_circle else lambda v, k: 1.0
    n = len(points)
    for _ in range(2):
        for i in range(2 * n - 1, -1, -1):  # braking: reach each point slow enough
            j, k = i % n, (i + 1) % n
            brake = float(config.brake_at(speed[k])) * share(speed[k], kappa[k])
            speed[j] = min(speed[j], math.sqrt(speed[k] ** 2 + 2 * brake * step[j]))
    for _ in range(2):
        for i in range(2 * n):  # speeding up: no faster than the engine allows
            j, k = i % n, (i + 1) % n
            accel = float(config.accel_at(speed[j])) * share(speed[j], kappa[j])
            speed[k] = min(speed[k], math.sqrt(speed[j] ** 2 + 2 * accel * step[j]))
    return speed


def grip_left(speed: float, kappa: float, config: StackConfig) -> float:
    """The share of a longitudinal limit left at ``speed`` on a bend of curvature ``kappa`` when the
    tyres' grip is a friction circle: √(1 − (V²κ/lateral(V))²), 0 at the cornering limit."""
    used = min(speed * speed * kappa / float(config.lateral_at(speed)), 1.0)
    return math.sqrt(1.0 - used * used)


class TrackReference:
    """The centreline (or the racing line) driven at its speed profile, as ξ = (p_x, ṗ_x, p_y, ṗ_y)
    over time."""

    def __init__(self, centerline: np.ndarray, config: StackConfig) -> None:
        self.points = np.asarray(centerline, dtype=float)
        if config.line != "centre":
            self.points = racing_line(self.points, GEOMETRY.track_half_width - config.line_margin)
        self.speed = speed_profile(self.points, config)
        if config.line == "fastest":
            self._fastest(np.asarray(centerline, dtype=float), config)
        segment = np.roll(self.points, -1, axis=0) - self.points
        self.length = np.linalg.norm(segment, axis=1)
        self.tangent = segment / np.maximum(self.length[:, None], 1e-9)
        self.arc = np.concatenate([[0.0], np.cumsum(self.length)])  # arc length at each point; [-1]: lap
        self._lists = (self.arc.tolist(), self.length.tolist(), self.speed.tolist())
        self.index = 0

    def _fastest(self, centre: np.ndarray, config: StackConfig) -> None:
        """Replace the racing line by the line of the fastest limit lap, if the profile laps it faster."""
        normal = normals(centre)
        start = np.einsum("ij,ij->i", self.points - centre, normal)
        limits = (config.accel_at, config.brake_at, config.lateral_at)
        half_width = GEOMETRY.track_half_width - config.line_margin
        offsets = fastest_offsets(centre, normal, start, half_width, config.top_speed, limits, config.fastest)
        points = centre + offsets[:, None] * normal
        speed = speed_profile(points, config)
        if standing_lap_time(points, speed, config) < standing_lap_time(self.points, self.speed, config):
            self.points, self.speed = points, speed

    def progress(self, position: np.ndarray) -> float:
        """Arc length of the point of the centreline nearest ``position``, searched near the last one
        (a lap's start and end are the same place, so a global search could jump a lap)."""
        n = len(self.points)
        window = (self.index + np.arange(-5, 40)) % n
        distances = np.sum((self.points[window] - position) ** 2, axis=1)
        self.index = int(window[np.argmin(distances)])
        i = self.index
        along = float(np.dot(position - self.points[i], self.tangent[i]))
        return self.arc[i] + along

    def states(self, s: float, speed: float, steps: int, dt: float, config: StackConfig) -> np.ndarray:
        """ξ at ``steps`` + 1 times dt apart from arc length s, starting at ``speed`` and moving toward
        the profile no faster than the config's speed-up and slow-down limits allow, along the line.
        The speeds are stepped in plain floats (this runs every replan), the positions in one go."""
        lap, n = float(self.arc[-1]), len(self.points)
        arc, length, profile = self._lists
        accel, brake = _curve(config.accel_limit), _curve(config.brake_limit)
        at, speeds = np.empty(steps + 1), np.empty(steps + 1)
        for k in range(steps + 1):
            at[k], speeds[k] = s, speed
            along = s % lap
            i = (bisect.bisect_right(arc, along) - 1) % n
            t = (along - arc[i]) / max(length[i], 1e-9)
            target = (1 - t) * profile[i] + t * profile[(i + 1) % n]
            s += speed * dt
            speed = min(max(target, speed - _interp(speed, *brake) * dt), speed + _interp(speed, *accel) * dt)
        along = at % lap
        i = (np.searchsorted(self.arc, along, side="right") - 1) % n
        t = ((along - self.arc[i]) / np.maximum(self.length[i], 1e-9))[:, None]
        position = (1 - t) * self.points[i] + t * self.points[(i + 1) % n]
        velocity = speeds[:, None] * self.tangent[i]
        return np.stack([position[:, 0], velocity[:, 0], position[:, 1], velocity[:, 1]], axis=1)


@functools.cache
def _curve(knots: tuple[tuple[float, float], ...]) -> tuple[list[float], list[float]]:
    return [float(k[0]) for k in knots], [float(k[1]) for k in knots]


def _interp(x: float, xs: list[float], ys: list[float]) -> float:
    """``np.interp`` for one float (flat beyond the ends), without numpy's per-call cost."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    j = bisect.bisect_right(xs, x)
    return ys[j - 1] + (x - xs[j - 1]) / (xs[j] - xs[j - 1]) * (ys[j] - ys[j - 1])


def limit_lap_time(reference: TrackReference, config: StackConfig) -> float:
    """The lap of the reference's speed profile from a standing start at its line's first point, as
    CarRacing starts: the fastest lap the limits the stack plans with (``config``) allow [s]."""
    return standing_lap_time(reference.points, reference.speed, config)


def friction_circle_lap_time(reference: TrackReference, config: StackConfig) -> float:
    """:func:`limit_lap_time` on the same line when the tyres' grip is a friction circle (speeding
    up and braking in a bend take from its cornering grip, :func:`grip_left`): a tighter bound on the
    lap the car can drive, the stack's own unless it plans on the circle (``friction_circle``) [s]."""
    circle = dataclasses.replace(config, friction_circle=True)
    return standing_lap_time(reference.points, speed_profile(reference.points, circle), circle)


def standing_profile(points: np.ndarray, speed: np.ndarray, config: StackConfig) -> np.ndarray:
    """The profile ``speed`` on the closed line ``points`` from rest at its first point (speeding up
    no faster than ``config`` allows, on the friction circle with its ``friction_circle``)."""
    step = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    kappa = np.abs(curvature(points, config.curvature_window))
    start = speed.copy()
    start[0] = 0.0
    for i in range(len(speed) - 1):
        share = grip_left(start[i], kappa[i], config) if config.friction_circle else 1.0
        accel = float(config.accel_at(start[i])) * share
        start[i + 1] = min(start[i + 1], math.sqrt(start[i] ** 2 + 2 * accel * step[i]))
    return start


def segment_times(points: np.ndarray, speed: np.ndarray, config: StackConfig) -> np.ndarray:
    """The time [s] from each point of the closed line to the next at the standing-start profile
    (:func:`standing_profile`; the last segment closes the lap at the flying speed)."""
    step = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    start = standing_profile(points, speed, config)
    end = np.append(start[1:], speed[0])
    return step / np.maximum(0.5 * (start + end), 1e-9)


def standing_lap_time(points: np.ndarray, speed: np.ndarray, config: StackConfig) -> float:
    """The lap [s] of the closed line ``points`` at the profile ``speed``, from rest at its first point
    (speeding up no faster than ``config`` allows, on the friction circle with its ``friction_circle``)."""
    return float(np.sum(segment_times(points, speed, config)))


def within_bound(v: np.ndarray, bound: float, norm: Literal["inf", "2"]) -> np.ndarray:
    """v scaled onto the disc ‖v‖₂ ≤ bound (norm "2": its direction kept), or clipped per axis
    (norm "inf")."""
    if norm == "inf":
        return np.clip(v, -bound, bound)
    size = float(np.linalg.norm(v))
    return v if size <= bound else v * (bound / size)


def load_pedal_map(path: str | Path) -> Callable[[np.ndarray], np.ndarray]:
    """The preprocessing net at ``path`` (``model.pt``, ``model.onnx`` or their folder, which means
    ``model.pt``) as a numpy function: rows of (desired acceleration, speed) → rows of (gas, brake)."""
    path = Path(path)
    if path.is_dir():
        path = path / "model.pt"
    if not path.is_file():
        raise PedalMapError(
            f"preprocessing net '{path}' does not exist: train one with 'lfbl-learn preprocess' (make e2) "
            "and pass its model.pt or model.onnx (or folder)"
        )
    probe = PEDAL_PROBE.astype(np.float32)
    try:
        net = load_policy(path)
        out = np.asarray(net(probe), dtype=float)
    except Exception as err:  # torch and onnxruntime raise many kinds for a file that is not a net
        first = first_line(err)
        raise PedalMapError(
            f"'{path}' is not a preprocessing net from lfbl-learn preprocess ({first})"
        ) from None
    if out.shape != (len(probe), 2):
        raise PedalMapError(
            f"'{path}' maps (acceleration, speed) to shape {out.shape[1:]}, not (gas, brake): it is not a "
            "preprocessing net from lfbl-learn preprocess"
        )
    if not np.isfinite(out).all():
        accel, speed = probe[~np.isfinite(out).all(axis=1)][0]
        raise PedalMapError(
            f"the preprocessing net '{path}' gives NaN or inf pedals (first at acceleration {accel:g}, speed "
            f"{speed:g} units): the file is damaged or its training diverged; train it again with "
            "lfbl-learn preprocess"
        )
    return net


PEDAL_PROBE = np.stack(np.meshgrid(np.linspace(-400, 400, 21), np.linspace(0, 150, 16)), -1).reshape(-1, 2)
"""(acceleration, speed) rows a pedal net is checked on when loaded: past every acceleration the
stack asks for and every speed CarRacing reaches, in its own units."""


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
        engine = _interp(float(x[3]), *_curve(c.accel_limit))  # plain floats: this runs every step
        if last is None:
            return engine
        ax, ay = (vx - last[0]) / GEOMETRY.dt, (vy - last[1]) / GEOMETRY.dt
        lateral = abs(ax * vy - ay * vx) / max(math.hypot(vx, vy), 1e-6)
        used = min(lateral / _interp(float(x[3]), *_curve(c.lateral_limit)), 1.0)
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
        to v and ``u_noise`` to the law's u; ``lag`` (:func:`collectors.carracing.lag_state`) goes to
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
