"""The CarRacing stack's settings: its reference, planner, tracker and limits, each limit a curve of speed."""

from __future__ import annotations

import bisect
import functools
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np

from collectors.control.controller import ControllerConfig
from collectors.control.planner import (
    TrackerConfig,
)
from collectors.plants.bicycle import InputLimits
from collectors.racing.fastest_line import FastestLineConfig
from lfbl_data.config import ConfigError, Domain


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
    is the car's full-gas acceleration in 5-unit speed bands (``python -m collectors.racing.limits``;
    a constant 45 asked for more than the engine gives above 80)"""
    brake_limit: tuple[tuple[float, float], ...] = ((0.0, 150.0),)
    """the largest slow-down the speed profile asks for, as ``accel_limit``: a constant 150, what the
    brakes give at 0.6 (``python -m collectors.racing.limits``), the top of the range the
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
    within ``line_margin`` of the road's edges (:mod:`collectors.racing.racing_line`), or the line whose
    speed profile laps fastest within the same margin (:mod:`collectors.racing.fastest_line`, about a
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
    acceleration; ``python -m collectors.racing.limits`` measures the grip it may use)"""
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
        return np.interp(speed, *limit_knots(self.accel_limit))

    def brake_at(self, speed):
        """The slow-down limit at ``speed`` [units/s²]."""
        return np.interp(speed, *limit_knots(self.brake_limit))

    def lateral_at(self, speed):
        """The cornering limit on V²κ at ``speed`` [units/s²]."""
        return np.interp(speed, *limit_knots(self.lateral_limit))


@functools.cache
def limit_knots(knots: tuple[tuple[float, float], ...]) -> tuple[list[float], list[float]]:
    return [float(k[0]) for k in knots], [float(k[1]) for k in knots]


def interp_scalar(x: float, xs: list[float], ys: list[float]) -> float:
    """``np.interp`` for one float (flat beyond the ends), without numpy's per-call cost."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    j = bisect.bisect_right(xs, x)
    return ys[j - 1] + (x - xs[j - 1]) / (xs[j] - xs[j - 1]) * (ys[j] - ys[j - 1])
