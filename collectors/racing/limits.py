"""Measure the CarRacing car's limits on road grip: top speed, acceleration, braking, cornering.

``python -m collectors.racing.limits [--json]`` drives gymnasium's own Box2D car (its
``car_dynamics.Car``, stepped as ``CarRacing.step`` steps it: commands, ``car.step``, ``world.Step``
at 50 FPS) in an empty world whose every wheel touches a road tile (road friction 1.0), so the car
never reaches grass and each limit is the tyres' and the engine's, not the track's:

- **straight line**: full gas from rest; the top speed, and the acceleration dV/dt at each speed band;
- **speed-up from a cruise**: at each speed, the speed held for a second, then full gas; the mean
  acceleration over the next ``rolling_seconds`` (the gas's 0.1-a-step ramp included): 30–44 % under
  the 60–80 band's from rest at 60, 70 and 80 units/s, most of it the ramp. Then, from a cruise at
  ``rolling_from`` (a corner's exit), full gas held: the acceleration by speed band once the ramp is
  over, the engine's power curve for a rolling car: 40.5 at 60–65 falling to 33.4 at 75–80 units/s,
  against 43.8 from rest (there the rear wheels spin and the speed-up is the tyres' grip; a rolling
  wheel gets CarRacing's P·gas/(|ω| + 5), which falls with speed);
- **braking**: from 60 units/s, at each brake level, the mean deceleration down to 20 units/s;
- **cornering**: at each held speed (a proportional pedal), the steer ramped from 0 to full lock over
  ``ramp`` seconds; the largest lateral acceleration (perpendicular to the velocity, a 0.5 s moving
  mean) before the nose turns ``SLIDING`` away from the velocity.

These are the numbers the E3 stack's limits (``StackConfig.accel_limit``, ``brake_limit``,
``lateral_limit``, functions of speed) are derived from (issues #12, #26); units are CarRacing's world units.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from dataclasses import dataclass

import numpy as np

FPS = 50
DT = 1.0 / FPS


class _RoadTile:
    road_friction = 1.0


@dataclass(frozen=True)
class LimitsConfig:
    """What to measure and for how long."""

    top_speed_seconds: float = 40.0
    """full gas for this long to find the top speed"""
    speed_bands: tuple[float, ...] = (10.0, 20.0, 40.0, 60.0, 80.0, 95.0)
    """edges of the speed bands the acceleration is averaged over [units/s]"""
    rolling_speeds: tuple[float, ...] = (40.0, 60.0, 70.0, 80.0, 90.0)
    """speeds [units/s] full gas is measured from a cruise at"""
    rolling_seconds: float = 0.5
    """how long full gas is held after the cruise [s]"""
    rolling_from: float = 50.0
    """the cruise [units/s] the rolling car's speed-up by band is measured from"""
    rolling_bands: tuple[float, ...] = (55.0, 60.0, 65.0, 70.0, 75.0, 80.0, 85.0, 90.0, 95.0)
    """edges of the speed bands [units/s] the rolling car's acceleration is averaged over"""
    brake_levels: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    cornering_speeds: tuple[float, ...] = (30.0, 40.0, 60.0, 80.0)
    """speeds [units/s] the cornering grip is measured at"""
    ramp: float = 8.0
    """seconds over which the steer is ramped to full lock"""


class TestCar:
    """gymnasium's CarRacing car alone in a world, on road grip everywhere."""

    def __init__(self) -> None:
        import Box2D
        from gymnasium.envs.box2d.car_dynamics import Car

        self.world = Box2D.b2World((0, 0))
        self.car = Car(self.world, 0.0, 0.0, 0.0)
        for wheel in self.car.wheels:
            wheel.tiles = {_RoadTile()}

    def step(self, steer: float, gas: float, brake: float) -> None:
        self.car.steer(-steer)  # as CarRacing.step: a negative steer turns left
        self.car.gas(gas)
        self.car.brake(brake)
        self.car.step(DT)
        self.world.Step(DT, 6 * 30, 2 * 30)
        for wheel in self.car.wheels:  # contacts never reach a tile here: keep the road under it
            wheel.tiles = {_RoadTile()}

    @property
    def speed(self) -> float:
        return float(np.linalg.norm(self.car.hull.linearVelocity))

    @property
    def velocity(self) -> np.ndarray:
        return np.array(self.car.hull.linearVelocity, dtype=float)

    @property
    def slip(self) -> float:
        """The angle [rad] between the hull's nose and its velocity."""
        nose = np.array(self.car.hull.GetWorldVector((0.0, 1.0)), dtype=float)
        v = self.velocity
        return float(abs(math.atan2(nose[0] * v[1] - nose[1] * v[0], nose @ v)))


def at_speed(speed: float) -> TestCar:
    """A test car brought from rest to ``speed`` [units/s] at full gas, on a straight."""
    car = TestCar()
    while car.speed < speed:
        car.step(0.0, 1.0, 0.0)
    return car


def _cruising(speed: float) -> TestCar:
    """A test car at ``speed`` that has held it for a second (a proportional pedal), its wheels rolling."""
    car = at_speed(speed)
    for _ in range(FPS):
        pedal = float(np.clip(0.2 + 0.1 * (speed - car.speed), -1.0, 1.0))
        car.step(0.0, max(pedal, 0.0), max(-pedal, 0.0))
    return car


def straight_line(config: LimitsConfig) -> dict:
    """Full gas from rest: top speed and the mean acceleration in each speed band."""
    car = TestCar()
    speeds = []
    for _ in range(round(config.top_speed_seconds * FPS)):
        car.step(0.0, 1.0, 0.0)
        speeds.append(car.speed)
    speed = np.asarray(speeds)
    return {"top_speed": float(speed.max()), "accel_by_speed": _band_means(speed, config.speed_bands)}


def _band_means(speed: np.ndarray, edges: tuple[float, ...]) -> dict[str, float | None]:
    """The mean acceleration dV/dt of a speed trace (one sample a step) in each band between ``edges``."""
    accel = np.gradient(speed, DT)
    bands = {}
    for low, high in itertools.pairwise(edges):
        inside = (speed >= low) & (speed < high)
        bands[f"{low:g}-{high:g}"] = float(accel[inside].mean()) if inside.any() else None
    return bands


def from_cruise(config: LimitsConfig) -> dict[str, float]:
    """At each speed: full gas up to it, a second held there (a proportional pedal), then the mean
    acceleration over ``rolling_seconds`` of full gas."""
    out = {}
    for target in config.rolling_speeds:
        car = _cruising(target)
        v0, steps = car.speed, round(config.rolling_seconds * FPS)
        for _ in range(steps):
            car.step(0.0, 1.0, 0.0)
        out[f"{target:g}"] = (car.speed - v0) / (steps * DT)
    return out


def rolling(config: LimitsConfig) -> dict[str, float | None]:
    """From a cruise at ``rolling_from``, full gas held: the mean acceleration in each of the
    ``rolling_bands`` (above the cruise, so the gas's ramp is over)."""
    car = _cruising(config.rolling_from)
    speeds = []
    while car.speed < config.rolling_bands[-1] and len(speeds) < 30 * FPS:
        car.step(0.0, 1.0, 0.0)
        speeds.append(car.speed)
    return _band_means(np.asarray(speeds), config.rolling_bands)


def braking(config: LimitsConfig, start: float = 60.0, stop: float = 20.0) -> dict[str, float]:
    """Mean deceleration from ``start`` to ``stop`` units/s at each brake level."""
    out = {}
    for level in config.brake_levels:
        car = at_speed(start)
        v0, steps = car.speed, 0
        while car.speed > stop and steps < 20 * FPS:
            car.step(0.0, 0.0, level)
            steps += 1
        out[f"{level:g}"] = (v0 - car.speed) / max(steps * DT, DT) if steps else math.nan
    return out


SLIDING = 0.25
"""Slip [rad] between nose and velocity beyond which the car slides: the cornering run stops there."""


def cornering(config: LimitsConfig) -> dict[str, float]:
    """The largest lateral acceleration (perpendicular to the velocity, a 0.5 s mean) at each held
    speed while the steer ramps up, until the car slides."""
    out = {}
    window = FPS // 2
    for target in config.cornering_speeds:
        car = at_speed(target)
        lateral = []
        for k in range(round(config.ramp * FPS)):
            before = car.velocity
            pedal = float(np.clip(0.2 * (target - car.speed), -1.0, 1.0))
            car.step(k / (config.ramp * FPS), max(pedal, 0.0), max(-pedal, 0.0))
            accel, v = (car.velocity - before) / DT, car.velocity
            lateral.append(abs(v[0] * accel[1] - v[1] * accel[0]) / max(np.linalg.norm(v), 1e-9))
            if car.slip > SLIDING:
                break
        smooth = (
            np.convolve(lateral, np.ones(window) / window, mode="valid") if len(lateral) >= window else [0.0]
        )
        out[f"{target:g}"] = float(np.max(smooth))
    return out


def measure(config: LimitsConfig | None = None) -> dict:
    config = config or LimitsConfig()
    return {
        "straight_line": straight_line(config),
        "from_cruise": from_cruise(config),
        "rolling": rolling(config),
        "braking": braking(config),
        "cornering": cornering(config),
    }


def format_limits(limits: dict, config: LimitsConfig = LimitsConfig()) -> str:
    s = limits["straight_line"]
    lines = [f"top speed                 {s['top_speed']:.1f} units/s (full gas for the whole run)"]
    lines += [
        f"full-gas acceleration     {band} units/s: {a:.1f} units/s²"
        if a is not None
        else f"  {band}: not reached"
        for band, a in s["accel_by_speed"].items()
    ]
    lines += [
        f"full gas from a cruise at {v:>4} units/s: {a:.1f} units/s² (mean of the first "
        f"{config.rolling_seconds:g} s)"
        for v, a in limits["from_cruise"].items()
    ]
    lines += [
        f"rolling full gas {band:>5} units/s: {a:.1f} units/s² (from a cruise at {config.rolling_from:g})"
        if a is not None
        else f"rolling full gas {band:>5} units/s: not reached"
        for band, a in limits["rolling"].items()
    ]
    lines += [
        f"braking at brake {b:<4}    {d:.1f} units/s² (60 → 20 units/s)" for b, d in limits["braking"].items()
    ]
    lines += [
        f"cornering at {v:>4} units/s {a:.1f} units/s² (largest lateral, 0.5 s mean, slip < {SLIDING} rad)"
        for v, a in limits["cornering"].items()
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m collectors.racing.limits", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--json", action="store_true", help="print the numbers as JSON")
    args = parser.parse_args(argv)
    limits = measure()
    print(json.dumps(limits, indent=2) if args.json else format_limits(limits))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
