"""A synthetic "real car" drive, written as a ROS 2 bag and as a CSV, for tests and benchmarks.

The car is the bicycle plant with a known mismatch against the mapping's geometry (its yaw dynamics
follow another l_r, its acceleration a gain and a drag), driven by a noisy speed and steering
controller; it stops once for ``stop`` seconds, and its odometry drops out for ``gap`` seconds. The
odometry (50 Hz) sits on the rear axle, the commands come at twice that rate. Its steering angle δ is
the one the mapping's geometry gives for the car's slip angle, so the mismatch the import must reveal
is exactly the plant's: ``exact_correction`` is what least squares should recover.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collectors.plants.bicycle import BicycleParams, rk4_step, steering_angle

EPOCH_NS = 1_700_000_000 * 1_000_000_000


@dataclass(frozen=True)
class SyntheticDrive:
    """The drive and how it is recorded."""

    plant: BicycleParams = BicycleParams(l_r=1.4, l_f=0.6, accel_gain=0.8, drag=0.15)
    """the car"""
    geometry: BicycleParams = BicycleParams(l_r=1.0, l_f=1.0)
    """what the mapping says (the nominal model)"""
    seconds: float = 120.0
    dt: float = 0.02
    stop: tuple[float, float] = (50.0, 54.0)
    """[start, end) of a standstill [s]"""
    gap: tuple[float, float] = (80.0, 81.0)
    """[start, end) of an odometry dropout [s]"""
    noise: tuple[float, float, float, float] = (5e-4, 3e-3, 3e-4, 2e-3)
    """standard deviation of the position [m], velocity [m/s], heading [rad] and yaw-rate [rad/s]
    measurements"""
    seed: int = 0


def drive(config: SyntheticDrive) -> dict[str, np.ndarray]:
    """The plant's states at each step (n+1, 5) and the commands held over each step (n, 2)."""
    rng = np.random.default_rng(config.seed)
    n = round(config.seconds / config.dt)
    t = np.arange(n) * config.dt
    target_speed = 5.0 + 2.5 * np.sin(2 * np.pi * t / 23.0) + 1.0 * np.sin(2 * np.pi * t / 7.0)
    target_speed[(t >= config.stop[0]) & (t < config.stop[1])] = 0.0
    target_beta = 0.22 * np.sin(2 * np.pi * t / 9.0) + 0.1 * np.sin(2 * np.pi * t / 3.1)
    x = np.zeros((n + 1, 5))
    x[0] = (0.0, 0.0, 0.0, 4.0, 0.0)
    u = np.zeros((n, 2))
    for k in range(n):
        speed, beta = x[k, 3], x[k, 4]
        accel = 2.0 * (target_speed[k] - speed) + rng.normal(0, 1.5)
        if target_speed[k] == 0.0:
            accel = -3.0 * speed
        u[k] = (np.clip(accel, -8, 8), np.clip(4.0 * (target_beta[k] - beta) + rng.normal(0, 0.8), -3, 3))
        x[k + 1] = rk4_step(x[k], u[k], config.plant, config.dt)
    return {"t": np.arange(n + 1) * config.dt, "x": x, "u": u}


def pedals(accel: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Throttle and brake (fractions) that command ``accel`` through the car's pedal law
    a = 6·throttle − 8·brake − 0.1·V (in the span of the importer's pedal map)."""
    pedal = accel + 0.1 * speed
    return np.maximum(pedal, 0.0) / 6.0, np.maximum(-pedal, 0.0) / 8.0


SENSOR_X = -1.0
"""Where the synthetic odometry sits: on the rear axle of the mapping's geometry."""


def measurements(config: SyntheticDrive, states: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What the car's sensors and command log record: odometry at each step (with noise, without the
    gap), and commands (steering angle, acceleration) at twice the rate."""
    rng = np.random.default_rng(config.seed + 1)
    x, t = states["x"], states["t"]
    psi, speed, beta = x[:, 2], x[:, 3], x[:, 4]
    yaw_rate = speed / config.plant.l_r * np.sin(beta)
    s_pos, s_vel, s_psi, s_rate = config.noise
    odom = {
        "t": t,
        "x": x[:, 0] + SENSOR_X * np.cos(psi) + rng.normal(0, s_pos, len(t)),
        "y": x[:, 1] + SENSOR_X * np.sin(psi) + rng.normal(0, s_pos, len(t)),
        "yaw": psi + rng.normal(0, s_psi, len(t)),
        "vx": speed * np.cos(beta) + rng.normal(0, s_vel, len(t)),
        "vy": speed * np.sin(beta) + yaw_rate * SENSOR_X + rng.normal(0, s_vel, len(t)),
        "yaw_rate": yaw_rate + rng.normal(0, s_rate, len(t)),
    }
    keep = ~((t >= config.gap[0]) & (t < config.gap[1]))
    odom = {k: v[keep] for k, v in odom.items()}
    # The command log runs at twice the odometry's rate: the steering angle δ of the slip angle the car
    # has at that moment (under the mapping's geometry), and the acceleration held over the step.
    beta = x[:, 4]
    beta_half = np.c_[beta[:-1], 0.5 * (beta[:-1] + beta[1:])].ravel()
    half = 0.5 * config.dt
    accel = states["u"][:, 0]
    throttle, brake = pedals(accel, speed[:-1])
    commands = {
        "t": np.repeat(t[:-1], 2) + np.tile([0.0, half], len(t) - 1),
        "steer": steering_angle(beta_half, config.geometry),
        "accel": np.repeat(accel, 2),
        "throttle": np.repeat(throttle, 2),
        "brake": np.repeat(brake, 2),
    }
    return {"odom": odom, "commands": commands}


def exact_correction(config: SyntheticDrive, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Δβ, Δα) = the plant's linearizing terms minus the geometry's, at states ``x``."""
    from collectors.control.controller import nominal_terms

    offset_p, gain_p, _ = nominal_terms(x, config.plant, 0.1)
    offset_m, gain_m, _ = nominal_terms(x, config.geometry, 0.1)
    return offset_p - offset_m, gain_p - gain_m


def write_csv(path: Path, recorded: dict[str, dict[str, np.ndarray]]) -> None:
    """One row per time stamp of either stream; a stream's columns are empty where it has no sample.
    Heading, yaw rate and steering in degrees, throttle in percent, time in milliseconds."""
    import polars as pl

    odom = (
        pl.DataFrame(recorded["odom"])
        .with_columns(
            (pl.col("yaw") * 180 / np.pi).alias("yaw_deg"),
            (pl.col("yaw_rate") * 180 / np.pi).alias("yaw_rate_dps"),
        )
        .drop("yaw", "yaw_rate")
    )
    commands = pl.DataFrame(recorded["commands"]).with_columns(
        (pl.col("steer") * 180 / np.pi).alias("steer_deg"), (pl.col("throttle") * 100).alias("throttle_pct")
    )
    frame = (
        odom.join(commands.drop("steer", "throttle"), on="t", how="full", coalesce=True)
        .sort("t")
        .with_columns((pl.col("t") * 1000).round(3).alias("time_ms"))
        .drop("t")
    )
    frame.select("time_ms", pl.exclude("time_ms")).write_csv(path)


def stamped_header(types: dict, t: float, frame: str):
    """A std_msgs/Header stamped ``t`` seconds after :data:`EPOCH_NS`, in ``frame``."""
    ns = EPOCH_NS + round(t * 1e9)
    stamp = types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def yaw_quaternion(yaw: float):
    return 0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))


def write_bag(path: Path, recorded: dict[str, dict[str, np.ndarray]], storage: str = "mcap") -> None:
    """A ROS 2 bag (rosbags' writer) with nav_msgs/Odometry on /odom and
    ackermann_msgs/AckermannDriveStamped on /drive, stamped in their headers."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from collectors.recorded.sources import typestore

    store = typestore()
    types = store.types
    odometry, drive_stamped = (
        store.types["nav_msgs/msg/Odometry"],
        store.types["ackermann_msgs/msg/AckermannDriveStamped"],
    )
    drive_type = types["ackermann_msgs/msg/AckermannDrive"]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3

    with Writer(path, version=8, storage_plugin=plugin) as writer:
        odom_conn = writer.add_connection("/odom", odometry.__msgtype__, typestore=store)
        drive_conn = writer.add_connection("/drive", drive_stamped.__msgtype__, typestore=store)
        o = recorded["odom"]
        for i in range(len(o["t"])):
            message = odometry_message(
                types, {k: float(v[i]) for k, v in o.items()}, stamped_header(types, o["t"][i], "map")
            )
            ns = EPOCH_NS + round(o["t"][i] * 1e9)
            writer.write(odom_conn, ns + 1_000_000, store.serialize_cdr(message, odometry.__msgtype__))
        c = recorded["commands"]
        for i in range(len(c["t"])):
            message = drive_stamped(
                header=stamped_header(types, c["t"][i], "base_link"),
                drive=drive_type(
                    steering_angle=c["steer"][i],
                    steering_angle_velocity=0.0,
                    speed=0.0,
                    acceleration=c["accel"][i],
                    jerk=0.0,
                ),
            )
            ns = EPOCH_NS + round(c["t"][i] * 1e9)
            writer.write(drive_conn, ns + 500_000, store.serialize_cdr(message, drive_stamped.__msgtype__))


def odometry_message(types: dict, o: dict[str, float], header):
    """A nav_msgs/Odometry message of one odometry sample (pose in the world, twist in the body)."""
    geometry = {
        name: types[f"geometry_msgs/msg/{name}"]
        for name in (
            "Pose",
            "PoseWithCovariance",
            "Point",
            "Quaternion",
            "Twist",
            "TwistWithCovariance",
            "Vector3",
        )
    }
    covariance = np.zeros(36)
    return types["nav_msgs/msg/Odometry"](
        header=header,
        child_frame_id="base_link",
        pose=geometry["PoseWithCovariance"](
            pose=geometry["Pose"](
                position=geometry["Point"](x=o["x"], y=o["y"], z=0.0),
                orientation=geometry["Quaternion"](*yaw_quaternion(o["yaw"])),
            ),
            covariance=covariance,
        ),
        twist=geometry["TwistWithCovariance"](
            twist=geometry["Twist"](
                linear=geometry["Vector3"](x=o["vx"], y=o["vy"], z=0.0),
                angular=geometry["Vector3"](x=0.0, y=0.0, z=o["yaw_rate"]),
            ),
            covariance=covariance,
        ),
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m collectors.recorded.synthetic DIR``: write DIR/drive.csv and DIR/drive_bag/."""

    from lfbl_data.cli import Parser, run_command
    from lfbl_data.config import ConfigError

    parser = Parser(
        prog="python -m collectors.recorded.synthetic",
        description="Write a synthetic recorded drive (the bicycle with a known mismatch against "
        "examples/import/*.toml's geometry) as DIR/drive.csv and the ROS 2 bag DIR/drive_bag.",
    )
    parser.add_argument("out", type=Path, metavar="DIR")
    parser.add_argument("--seed", type=int, default=0, help="the drive's seed")
    parser.add_argument("--seconds", type=float, default=120.0, help="the drive's length [s] (≥ 90)")
    args = parser.parse_args(argv)

    def run() -> None:
        if args.seconds < 90:
            raise ConfigError("--seconds must be at least 90 (the drive stops at 50 s, drops out at 80 s)")
        config = SyntheticDrive(seconds=args.seconds, seed=args.seed)
        recorded = measurements(config, drive(config))
        args.out.mkdir(parents=True, exist_ok=True)
        if (args.out / "drive_bag").exists():
            raise FileExistsError(f"{args.out / 'drive_bag'} exists: give another DIR or remove it")
        write_csv(args.out / "drive.csv", recorded)
        write_bag(args.out / "drive_bag", recorded)
        print(f"wrote {args.out / 'drive.csv'} and {args.out / 'drive_bag'}")

    return run_command(parser.prog, run)


if __name__ == "__main__":
    raise SystemExit(main())
