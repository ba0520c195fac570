"""A drive of a car with real tyres, recorded as a real car records it: a ROS 2 bag.

The car is CommonRoad's single-track drift model (:mod:`collectors.plants.single_track`, Pacejka
tyres, load transfer, wheel dynamics) or its multi-body model (``model="mb"``,
:mod:`collectors.plants.multi_body`: body roll, pitch and heave on the suspension, four wheels,
camber) with one of the library's parameter sets (vehicle 2, a BMW 320i, by default). A driver
follows a target speed and a target steering angle that swing the car through bends up to
``peak_lateral`` of lateral acceleration (near what the tyres allow at speed): its steering command
is an angle the steering turns to at the car's own rate limit, its speed command an acceleration the
car holds to its limits. ``cars`` drives are simulated at once (the plant is batched), each written
as its own bag, as a team's drives are; each holds what a car logs:

- ``/odom`` (nav_msgs/Odometry, ``odom_rate`` Hz): the rear axle's pose in the world and its twist
  in the body frame, with noise; it drops out once for ``gap`` seconds;
- ``/imu`` (sensor_msgs/Imu, ``imu_rate`` Hz): body accelerations and yaw rate at the centre of
  gravity, with a constant bias and noise;
- ``/drive`` (ackermann_msgs/AckermannDriveStamped, ``command_rate`` Hz): the commanded steering
  angle and acceleration;

each message stamped in its header with a jitter of ``jitter`` seconds. ``examples/import/
ros2_tyre_car.toml`` maps it for ``lfbl-import ros2``: the nominal model is the extended kinematic
bicycle with the car's geometry, so what a learner must find is the tyres' physics (slip angles, load
transfer, wheel slip) and the steering's lag and rate limit, not an edited parameter.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from tqdm import tqdm

from collectors.plants.single_track import CarParams, car_params, servo_rate
from collectors.plants.tyre_car import TyreCar
from collectors.recorded import mapping as m
from collectors.recorded.mapping import ImportMap
from collectors.recorded.synthetic import EPOCH_NS, odometry_message, stamped_header, yaw_quaternion
from lfbl_data.config import Domain

SIM_DT = 0.005
"""The drive's step [s]: every stream is sampled from it (the plant itself steps at 1 ms inside)."""
MAX_CURVATURE = 0.05
"""the tightest bend the driver steers for [1/m] (a 20 m radius)"""
PEDAL = (-3.0, 2.0)
"""the accelerations [m/s²] the driver's speed control asks for at most (braking at the tyres' limit
while steering spins this car, as it would a real one)"""
GRIP_EASE = 9.0
"""the lateral acceleration [m/s²] at which the driver would brake no more (near the tyres' grip):
below it the brakes are eased by 1 − (lateral / GRIP_EASE)², to a fifth at least"""
CRAWL = 3.0
"""the target speed of the slow-down [m/s]"""
RATE_MAX = 1.0 / SIM_DT
"""the fastest a stream can be recorded [Hz]: every sample is taken from a step of the drive"""


@dataclass(frozen=True)
class TyreDrive:
    """``lfbl-collect tyre``: the drives and how they are recorded."""

    vehicle: Annotated[int, Domain(ge=1, le=3)] = 2
    """the ``vehiclemodels`` parameter set (1: Ford Escort, 2: BMW 320i, 3: VW Vanagon)"""
    model: Literal["std", "mb"] = "std"
    """the tyre model that moves the car: std, the single-track drift model; mb, the multi-body model"""
    cars: Annotated[int, Domain(ge=1, le=256)] = 16
    """drives, simulated together, each its own bag"""
    seconds: Annotated[float, Domain(ge=5, le=3600)] = 40.0
    """each drive's length [s] (the import keeps episodes of 4 s and longer)"""
    peak_lateral: Annotated[float, Domain(gt=0, le=12)] = 7.5
    """the lateral acceleration [m/s²] the target steering reaches at its peaks (the tyres' peak
    friction p_dy1 = 1.05 gives about 10, the car holds 9.7 in a steady bend at 20 m/s; at 8 one
    car in 16 spins under braking, at 7 with braking at 5 m/s² the car spins)"""
    speed_range: Annotated[tuple[float, float], Domain(length=2, ordered=True, ge=1, le=60)] = (8.0, 24.0)
    """the target speed's range [m/s]"""
    stop: Annotated[tuple[float, float], Domain(length=2, ordered=True, ge=0, le=1)] = (0.5, 0.6)
    """[start, end) of a slow-down to 3 m/s (:data:`CRAWL`), as fractions of the drive"""
    gap: Annotated[tuple[float, float], Domain(length=2, ordered=True, ge=0, le=1)] = (0.8, 0.825)
    """[start, end) of an odometry dropout, as fractions of the drive"""
    odom_rate: Annotated[float, Domain(ge=1, le=RATE_MAX)] = 50.0
    """the odometry's rate [Hz]"""
    imu_rate: Annotated[float, Domain(ge=1, le=RATE_MAX)] = 200.0
    """the IMU's rate [Hz]"""
    command_rate: Annotated[float, Domain(ge=1, le=RATE_MAX)] = 100.0
    """the commands' rate [Hz]"""
    jitter: Annotated[float, Domain(ge=0, le=0.1)] = 1e-3
    """standard deviation of the header stamps' error [s]"""
    odom_noise: Annotated[tuple[float, float, float, float], Domain(length=4, ge=0, le=10)] = (
        5e-3, 2e-2, 5e-4, 5e-3,
    )  # fmt: skip
    """standard deviation of the position [m], velocity [m/s], heading [rad] and yaw rate [rad/s]"""
    imu_noise: Annotated[tuple[float, float], Domain(length=2, ge=0, le=10)] = (0.05, 2e-3)
    """standard deviation of the accelerations [m/s²] and the yaw rate [rad/s]"""
    imu_bias: Annotated[tuple[float, float, float], Domain(length=3, ge=-10, le=10)] = (0.08, -0.05, 1e-3)
    """the IMU's constant bias on a_x, a_y [m/s²] and the yaw rate [rad/s]"""
    simulator_logs: bool = True
    """also write each drive as an lfbl log from the simulator's own states (DIR/direct/car_NN.mcap,
    through the bags' mapping): what a perfect recording would give, beside the bags"""
    seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """the drives' seed"""


def _targets(config: TyreDrive, t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Each car's target speed [m/s] and target lateral acceleration [m/s²] over time (cars, steps):
    sums of slow sines with the seed's phases, the speed brought to a crawl during ``stop``."""
    low, high = config.speed_range
    phase = rng.uniform(0, 2 * np.pi, (4, config.cars, 1))
    swing = 0.5 * (np.sin(2 * np.pi * t / 37.0 + phase[0]) + 0.4 * np.sin(2 * np.pi * t / 11.0 + phase[1]))
    speed = low + (high - low) * (0.5 + swing / 1.4)
    stop = (t >= config.stop[0] * config.seconds) & (t < config.stop[1] * config.seconds)
    speed[:, stop] = CRAWL
    lateral = np.sin(2 * np.pi * t / 9.0 + phase[2]) * (0.6 + 0.4 * np.sin(2 * np.pi * t / 29.0 + phase[3]))
    return speed, config.peak_lateral * lateral


def _command(now: np.ndarray, car: TyreCar, speed_target: np.ndarray, lateral_target: np.ndarray):
    """The driver's (steering angle, acceleration) for the cars' states ``now``: the kinematic steering
    angle of the target lateral acceleration, on bends no tighter than a road's, and a gentle pedal
    that holds the target speed, its brakes eased in a bend (braking hard there unloads the rear tyres
    and spins the car)."""
    speed = car.planar(now)["v"]
    v = np.maximum(speed, 1.0)
    curvature = np.clip(lateral_target / v**2, -MAX_CURVATURE, MAX_CURVATURE)
    steer = np.arctan(car.params.wheelbase * curvature)
    ease = np.clip(1.0 - (v**2 * np.abs(curvature) / GRIP_EASE) ** 2, 0.2, 1.0)
    return steer, np.clip(1.5 * (speed_target - speed), PEDAL[0] * ease, PEDAL[1])


def drive(config: TyreDrive, progress: bool = False) -> dict:
    """The cars' states (cars, n+1, the model's width) every :data:`SIM_DT`, the commands held over
    each step (cars, n, 2) as (steering angle, acceleration), the inputs the cars got as (steering
    rate, acceleration), and the car (:class:`TyreCar`, its parameters ``car.params``); ``progress``
    shows a bar of the drive's simulated seconds."""
    car = TyreCar.of(config.model, config.vehicle)
    p = car.params
    rng = np.random.default_rng(config.seed)
    n, cars = round(config.seconds / SIM_DT), config.cars
    t = np.arange(n + 1) * SIM_DT
    target_speed, target_lateral = _targets(config, t, rng)
    x = np.zeros((cars, n + 1, car.width))
    x[:, 0] = car.start(target_speed[:, 0], rng.uniform(-np.pi, np.pi, cars))
    commands, inputs = np.zeros((cars, n, 2)), np.zeros((cars, n, 2))
    steer_noise, accel_noise = rng.normal(0, 0.004, (cars, n)), rng.normal(0, 0.4, (cars, n))
    # the driver sends a command every 1/command_rate s and the car holds it, so /drive records every
    # command the car got (a command per 5 ms step, recorded at 100 Hz, lost half of them)
    hold = _period(config.command_rate)
    seconds = round(config.seconds)
    bar = tqdm(total=seconds, unit="s", desc="driving (simulated s)", disable=not progress, file=sys.stderr)
    for k in range(n):
        if k % round(1 / SIM_DT) == 0 and k:
            bar.update()
        now = x[:, k]
        if k % hold == 0:
            steer, accel = _command(now, car, target_speed[:, k], target_lateral[:, k])
            steer, accel = steer + steer_noise[:, k], accel + accel_noise[:, k]
        commands[:, k] = np.column_stack([steer, accel])
        rate = servo_rate(steer, now, p)  # the steering angle is column 2 of either model's state
        inputs[:, k] = np.column_stack([rate, accel])
        x[:, k + 1] = car.step(now, inputs[:, k], SIM_DT)
    bar.update(bar.total - bar.n)
    bar.close()
    return {"t": t, "x": x, "commands": commands, "inputs": inputs, "car": car}


def _period(rate: float) -> int:
    """The drive's steps between two samples of a stream at ``rate`` Hz."""
    return max(1, round(1.0 / (rate * SIM_DT)))


def _every(t: np.ndarray, rate: float) -> np.ndarray:
    """Indices of the drive's steps at ``rate`` Hz."""
    return np.arange(0, len(t) - 1, _period(rate))


def measurements(config: TyreDrive, states: dict, car: int) -> dict[str, dict[str, np.ndarray]]:
    """What car ``car``'s streams record, each at its own rate, with its noise, bias, jitter and the
    dropout."""
    rng = np.random.default_rng([config.seed, car])
    t, x, model = states["t"], states["x"][car], states["car"]
    p = model.params
    planar = model.planar(x)
    psi, v, r, beta = planar["psi"], planar["v"], planar["r"], planar["beta"]

    def stamps(index: np.ndarray) -> np.ndarray:
        return t[index] + rng.normal(0, config.jitter, len(index))

    o = _every(t, config.odom_rate)
    o = o[~((t[o] >= config.gap[0] * config.seconds) & (t[o] < config.gap[1] * config.seconds))]
    s_pos, s_vel, s_psi, s_rate = config.odom_noise
    odom = {
        "t": stamps(o),
        "x": planar["x"][o] - p.b * np.cos(psi[o]) + rng.normal(0, s_pos, len(o)),  # the rear axle
        "y": planar["y"][o] - p.b * np.sin(psi[o]) + rng.normal(0, s_pos, len(o)),
        "yaw": psi[o] + rng.normal(0, s_psi, len(o)),
        "vx": v[o] * np.cos(beta[o]) + rng.normal(0, s_vel, len(o)),
        "vy": v[o] * np.sin(beta[o]) - r[o] * p.b + rng.normal(0, s_vel, len(o)),
        "yaw_rate": r[o] + rng.normal(0, s_rate, len(o)),
    }
    i = _every(t, config.imu_rate)
    a_x, a_y = model.body_acceleration(x[i], states["inputs"][car][i]).T
    s_acc, s_gyro = config.imu_noise
    b_x, b_y, b_r = config.imu_bias
    imu = {
        "t": stamps(i),
        "ax": a_x + b_x + rng.normal(0, s_acc, len(i)),
        "ay": a_y + b_y + rng.normal(0, s_acc, len(i)),
        "yaw_rate": r[i] + b_r + rng.normal(0, s_gyro, len(i)),
        "yaw": psi[i],
    }
    c = _every(t, config.command_rate)
    commands = {
        "t": stamps(c),
        "steer": states["commands"][car, c, 0],
        "accel": states["commands"][car, c, 1],
    }
    return {"odom": odom, "imu": imu, "commands": commands}


def write_bag(path: Path, recorded: dict[str, dict[str, np.ndarray]]) -> None:
    """The streams as a ROS 2 MCAP bag (rosbags' writer), each message stamped in its header and
    received 1 ms (odometry, IMU) or 0.5 ms (commands) later."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from collectors.recorded.sources import typestore

    store = typestore()
    types = store.types
    vector, quaternion = types["geometry_msgs/msg/Vector3"], types["geometry_msgs/msg/Quaternion"]
    imu_type, drive_stamped = types["sensor_msgs/msg/Imu"], types["ackermann_msgs/msg/AckermannDriveStamped"]
    drive_type = types["ackermann_msgs/msg/AckermannDrive"]

    def imu_message(s: dict[str, float]):
        zero = np.zeros(9)
        return imu_type(
            header=stamped_header(types, s["t"], "imu"),
            orientation=quaternion(*yaw_quaternion(s["yaw"])),
            orientation_covariance=zero,
            angular_velocity=vector(x=0.0, y=0.0, z=s["yaw_rate"]),
            angular_velocity_covariance=zero,
            linear_acceleration=vector(x=s["ax"], y=s["ay"], z=9.81),
            linear_acceleration_covariance=zero,
        )

    def drive_message(s: dict[str, float]):
        command = drive_type(
            steering_angle=s["steer"],
            steering_angle_velocity=0.0,
            speed=0.0,
            acceleration=s["accel"],
            jerk=0.0,
        )
        return drive_stamped(header=stamped_header(types, s["t"], "base_link"), drive=command)

    streams = {
        "/odom": (
            recorded["odom"],
            lambda s: odometry_message(types, s, stamped_header(types, s["t"], "map")),
            1_000_000,
        ),
        "/imu": (recorded["imu"], imu_message, 1_000_000),
        "/drive": (recorded["commands"], drive_message, 500_000),
    }
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        for topic, (samples, message_of, delay) in streams.items():
            msgtype = message_of({k: float(v[0]) for k, v in samples.items()}).__msgtype__
            connection = writer.add_connection(topic, msgtype, typestore=store)
            for j in range(len(samples["t"])):
                sample = {k: float(v[j]) for k, v in samples.items()}
                ns = EPOCH_NS + round(sample["t"] * 1e9) + delay
                writer.write(connection, ns, store.serialize_cdr(message_of(sample), msgtype))


def true_recording(states: dict, car: int):
    """What car ``car`` did, as the bag's mapping names it but from the simulator's own states: every
    step of the drive, exact (no noise, bias, jitter or dropout); the odometry at the rear axle, the
    commands held over each step. Imported through the bags' mapping, it is the lfbl log of the same
    drive that a perfect recording would give: beside the bag's import, what the recording and the
    import lose (:func:`collect_tyre` writes it with ``simulator_logs``)."""
    from collectors.recorded.series import Recording, Series

    t, x, model = states["t"], states["x"][car], states["car"]
    p = model.params
    planar = model.planar(x)
    psi, v, r, beta = planar["psi"], planar["v"], planar["r"], planar["beta"]
    stamp = EPOCH_NS + np.round(t * 1e9).astype(np.int64)
    a_x, a_y = model.body_acceleration(x[:-1], states["inputs"][car]).T
    held = stamp[:-1]  # a command is held from its step's start, as accelerations are measured there
    signals = {
        "position_x": Series(stamp, planar["x"] - p.b * np.cos(psi)),
        "position_y": Series(stamp, planar["y"] - p.b * np.sin(psi)),
        "heading": Series(stamp, psi),
        "velocity_x": Series(stamp, v * np.cos(beta)),
        "velocity_y": Series(stamp, v * np.sin(beta) - r * p.b),
        "yaw_rate": Series(stamp, r),
        "steering": Series(held, states["commands"][car, :, 0]),
        "accel": Series(held, states["commands"][car, :, 1]),
        "accel_x": Series(held, a_x),
        "accel_y": Series(held, a_y),
    }
    return Recording(signals, [])


SMOOTH = 5
"""The bags' Savitzky–Golay window [grid steps] (0.1 s at 50 Hz): it cuts the imported speed's error
against the car's by a quarter. Chosen on development roads 900–907 of 0, 5, 9, 15 and 25 (direct
from the bags lapped 28, 38, 15, 5 and 37 of 40; docs/experiments/tyres.md, "Smoothing the odometry")."""


def bag_mapping(p: CarParams) -> ImportMap:
    """``lfbl-import ros2``'s mapping of these bags for a car of geometry ``p`` (what
    ``examples/import/ros2_tyre_car.toml`` holds for vehicle 2): the odometry on the rear axle, the
    commands, the IMU's accelerations, and β the kinematic model's own, from the steering (with the
    measured slip angle as β the nominal law's steering winds up in a bend and spins the car at half
    its grip: docs/experiments/tyres.md). The states are smoothed over :data:`SMOOTH` grid steps before
    they are differentiated: the odometry's noise is what kept a law learned from these bags off
    the one learned from the simulator's states."""

    def on(topic: str, field: str, unit: str) -> m.Signal:
        return m.Signal(topic=topic, field=field, unit=unit)

    signals = m.Signals(
        velocity_frame="body",
        position_x=on("/odom", "pose.pose.position.x", "m"),
        position_y=on("/odom", "pose.pose.position.y", "m"),
        heading=on("/odom", "pose.pose.orientation", "quaternion"),
        velocity_x=on("/odom", "twist.twist.linear.x", "m/s"),
        velocity_y=on("/odom", "twist.twist.linear.y", "m/s"),
        yaw_rate=on("/odom", "twist.twist.angular.z", "rad/s"),
        steering=on("/drive", "drive.steering_angle", "rad"),
        accel=on("/drive", "drive.acceleration", "m/s^2"),
        accel_x=on("/imu", "linear_acceleration.x", "m/s^2"),
        accel_y=on("/imu", "linear_acceleration.y", "m/s^2"),
    )
    return m.ImportMap(
        signals=signals,
        vehicle=m.Vehicle(l_r=p.b, l_f=p.a, sensor_x=-p.b),
        time=m.Time(stamp="header"),
        align=m.Align(rate=50.0, max_staleness=0.1, smooth=SMOOTH),
        episodes=m.Episodes(min_speed=2.0, min_duration=4.0, max_duration=10.0),
        beta="steering",
    )


def exact_mapping(mapping: ImportMap) -> ImportMap:
    """``mapping`` without smoothing: the simulator's own states have no noise to filter."""
    return dataclasses.replace(mapping, align=dataclasses.replace(mapping.align, smooth=0))


MAPPING = "import.toml"
"""the bags' mapping for ``lfbl-import ros2``, written beside them"""


def collect_tyre(config: TyreDrive, out: Path, progress: bool = True, overwrite: bool = False) -> dict:
    """``lfbl-collect tyre``: simulate the drives and write each as the ROS 2 bag ``out/car_NN``, their
    mapping ``out/import.toml`` (the car's geometry, :func:`bag_mapping`), the resolved config
    ``out/config.toml`` and, with ``config.simulator_logs``, each drive as the lfbl log
    ``out/direct/car_NN.mcap`` from the simulator's own states (:func:`true_recording`, through that
    mapping less its smoothing). Nothing is written before the drive is simulated; returns a summary."""
    import shutil
    import time

    from collectors.recorded.import_log import write_recording
    from lfbl_data.config import to_toml
    from lfbl_data.files import write_text

    start = time.perf_counter()
    bags = [out / f"car_{car:02d}" for car in range(config.cars)]
    logs = [out / "direct" / f"{bag.name}.mcap" for bag in bags] if config.simulator_logs else []
    outputs = [*bags, *logs, out / MAPPING, out / "config.toml"]
    if (existing := [o for o in outputs if o.exists()]) and not overwrite:
        raise FileExistsError(f"{existing[0]} exists: give another folder, or --overwrite to replace it")
    mapping = bag_mapping(car_params(config.vehicle))
    exact = exact_mapping(mapping)
    states = drive(config, progress)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / MAPPING, MAPPING_HEADER.format(vehicle=config.vehicle) + to_toml(mapping))
    write_text(out / "config.toml", to_toml(config))
    for car, bag in enumerate(tqdm(bags, unit="bag", desc="writing", disable=not progress, file=sys.stderr)):
        shutil.rmtree(bag, ignore_errors=True)  # rosbags' writer refuses an existing bag
        write_bag(bag, measurements(config, states, car))
        if logs:
            command = f"lfbl-collect tyre (car {car}, the simulator's own states)"
            recording = true_recording(states, car)
            write_recording(recording, "ros2", bag, exact, logs[car], command=command, overwrite=overwrite)
    seconds = time.perf_counter() - start
    return {"bags": len(bags), "path": str(out), "seconds": seconds}


MAPPING_HEADER = """# lfbl-import ros2 BAG --map THIS_FILE --out LOG.mcap: the mapping of lfbl-collect tyre's
# bags of vehicle {vehicle} (its own geometry; the nominal model is the kinematic bicycle with it)

"""
