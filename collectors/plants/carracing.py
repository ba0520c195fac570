"""gymnasium's CarRacing as an lfbl plant: the bicycle-equivalent state of the Box2D car, and a fast
mode that skips the 96×96 pixel render every step takes.

CarRacing renders its pixel observation inside ``step()`` (about 6 ms of a 6.1 ms step here); the
physics and the reward never read it. :class:`StateCarRacing` overrides that one render and returns
the car's state instead, so physics and rewards are bit-identical to the default env's (tested over
1,000 seeded random steps); ``pixels=True`` keeps the pixel observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d.car_dynamics import SIZE, WHEEL_R, WHEELPOS
from gymnasium.envs.box2d.car_racing import FPS, TRACK_WIDTH, CarRacing

from collectors.plants.bicycle import BicycleParams


@dataclass(frozen=True)
class CarRacingGeometry:
    """What lfbl relies on about gymnasium's car, in one place (each checked by a test)."""

    front_axle: float = WHEELPOS[0][1] * SIZE
    """front axle, forward of the hull's origin [Box2D units]"""
    rear_axle: float = WHEELPOS[2][1] * SIZE
    """rear axle (negative: behind the origin)"""
    centre_of_mass: float = -0.08253
    """the hull's centre of mass, forward of its origin (the state is taken there) [Box2D units]"""
    dt: float = 1.0 / FPS
    """50 FPS"""
    steer_max: float = 0.4
    """the front wheels' joint limit [rad]. CarRacing's steer is the wheels' target angle in radians
    (negated): the joint turns toward −steer at up to 3 rad/s and stops at ±steer_max, so
    |steer| ≥ 0.4 is full lock"""
    gas_rate: float = 0.1
    """gas rises at most this much per step (and drops at once)"""
    brake_lock: float = 0.9
    """brake at or above this locks the wheels"""
    track_half_width: float = TRACK_WIDTH
    """half the road's width [Box2D units]"""

    @property
    def wheelbase(self) -> float:
        return self.front_axle - self.rear_axle

    @property
    def l_r(self) -> float:
        """centre of mass to rear axle"""
        return self.centre_of_mass - self.rear_axle

    @property
    def l_f(self) -> float:
        """centre of mass to front axle"""
        return self.front_axle - self.centre_of_mass


GEOMETRY = CarRacingGeometry()

CARRACING_MODEL = BicycleParams(
    l_r=GEOMETRY.l_r, l_f=GEOMETRY.l_f, accel_gain=1.0, slip_rate_gain=1.0, drag=0.0
)
"""The nominal model: a kinematic bicycle with CarRacing's axle positions (measured from the hull's
centre of mass, which the state is taken at) and unit gains."""


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def car_state(env: CarRacing) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, ẏ, extra) of the car: x = (p_x, p_y, ψ, V, β) at the hull's centre of mass, with ψ the
    heading of the car's nose (Box2D's body +y axis, so ψ = angle + π/2) and β the angle from the
    nose to the velocity (0 at rest); ẏ the centre of mass's velocity; extra in the order of
    ``lfbl_data.schema.CARRACING_GROUPS["extra"]`` (yaw rate, wheel speeds, front wheel angle, on road)."""
    hull = env.car.hull
    centre = hull.worldCenter
    velocity = hull.linearVelocity
    psi = wrap(hull.angle + 0.5 * math.pi)
    speed = math.hypot(velocity[0], velocity[1])
    beta = wrap(math.atan2(velocity[1], velocity[0]) - psi) if speed > 1e-9 else 0.0
    wheels = env.car.wheels
    on_road = sum(bool(w.tiles) for w in wheels) / len(wheels)
    extra = [hull.angularVelocity, *(w.omega for w in wheels), wheels[0].joint.angle, on_road]
    return (
        np.array([centre[0], centre[1], psi, speed, beta]),
        np.array([velocity[0], velocity[1]]),
        np.array(extra, dtype=float),
    )


def steer_of_wheel_angle(delta: float) -> float:
    """CarRacing's steer for the front wheel angle δ [rad] (positive turns left): −δ, clipped to the
    joint's range."""
    return float(np.clip(-delta, -GEOMETRY.steer_max, GEOMETRY.steer_max))


WHEEL_RADIUS = WHEEL_R * SIZE
"""the wheels' radius [Box2D units]"""

LAG_STATE = ("prev_gas", "prev_brake", "prev_steer", "wheel_angle", "rear_wheel_speed")
"""What CarRacing's actuators carry from one step to the next and the model's state does not show:
the previous command (the gas rises at most 0.1 per step), the front wheels' joint angle (it turns
toward the steer at up to 3 rad/s) and the rear wheels' rim speed [units/s] (wheel spin under gas,
lock under brake). Learned corrections may take features of it (``collectors.control.corrections``)."""


def rear_rim_speed(omega_rl, omega_rr):
    """The rear wheels' mean rim speed [units/s] from their angular speeds (numbers, arrays or polars
    expressions alike)."""
    return WHEEL_RADIUS * 0.5 * (omega_rl + omega_rr)


def lag_state(previous_command: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """The :data:`LAG_STATE` from the previous (steer, gas, brake) and :func:`car_state`'s extra."""
    rear = rear_rim_speed(extra[3], extra[4])
    return np.array([previous_command[1], previous_command[2], previous_command[0], extra[5], rear])


def nearest_point(centerline: np.ndarray, position: np.ndarray) -> int:
    """The index of the centreline point nearest ``position``."""
    return int(np.argmin(np.sum((centerline - position) ** 2, axis=1)))


def heading_error(centerline: np.ndarray, x: np.ndarray, lookahead: int) -> float:
    """The angle [rad] from the car's heading ψ to the centreline point ``lookahead`` tiles past the
    nearest one (positive: the point lies to the left)."""
    target = centerline[(nearest_point(centerline, x[:2]) + lookahead) % len(centerline)]
    return wrap(math.atan2(target[1] - x[1], target[0] - x[0]) - x[2])


def track_centerline(env: CarRacing) -> np.ndarray:
    """The track's centreline points (n, 2), in driving order."""
    return np.array([(x, y) for _, _, x, y in env.track])


class StateCarRacing(CarRacing):
    """CarRacing that skips the per-step pixel render unless ``pixels=True``.

    Without pixels the observation is (x, ẏ, extra) flattened: 5 + 2 + 7 numbers.
    """

    def __init__(self, pixels: bool = False, **kwargs) -> None:
        super().__init__(**kwargs)
        self.pixels = pixels
        if not pixels:
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(14,), dtype=np.float64)

    def _render(self, mode: str):
        if mode == "state_pixels" and not self.pixels:
            return None
        return super()._render(mode)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        if not self.pixels:
            obs = np.concatenate(car_state(self))
        return obs, reward, terminated, truncated, info
