"""A car with real tyres recorded as a real car records it: the bag holds each stream at its own rate
with its noise, bias, jitter and dropout, and ``lfbl-import ros2`` turns it into the car's true states
through the mapping's geometry (the car's own), as it would a real car's bag."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from collectors.cli import main as collect_main
from collectors.plants.single_track import car_params
from collectors.recorded.import_log import import_recording
from collectors.recorded.mapping import ImportMap
from collectors.recorded.tyre_drive import (
    SIM_DT,
    TyreDrive,
    bag_mapping,
    drive,
    exact_mapping,
    measurements,
    write_bag,
)
from lfbl_data import read_log
from lfbl_data.config import load_config
from tests.helpers import ROOT

pytestmark = pytest.mark.xdist_group("tyre-drive")  # one worker builds its recorded drive once

MAP = ROOT / "examples" / "import" / "ros2_tyre_car.toml"
CONFIG = TyreDrive(cars=1, seconds=12.0, seed=3)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("tyres")
    states = drive(CONFIG)
    streams = measurements(CONFIG, states, 0)
    write_bag(d / "bag", streams)
    mapping = load_config(ImportMap, MAP, [])
    summary = import_recording("ros2", d / "bag", mapping, d / "drive.mcap")
    return {"dir": d, "states": states, "streams": streams, "summary": summary}


@pytest.mark.parametrize("vehicle", [1, 2, 3])
def test_the_mapping_holds_the_cars_own_geometry(vehicle):
    """The collector's mapping of each car: its own axles, the odometry on the rear one; vehicle 2's
    is the example's (which rounds the geometry to 0.1 mm)."""
    mapping, p = bag_mapping(car_params(vehicle)), car_params(vehicle)
    assert (mapping.vehicle.l_r, mapping.vehicle.l_f, mapping.vehicle.sensor_x) == (p.b, p.a, -p.b)
    example = load_config(ImportMap, MAP, [])
    if vehicle == 2:
        assert dataclasses.replace(mapping, vehicle=example.vehicle) == example
        assert example.vehicle.l_r == pytest.approx(p.b, abs=1e-4)
        assert example.vehicle.l_f == pytest.approx(p.a, abs=1e-4)
    else:
        assert abs(mapping.vehicle.l_r - example.vehicle.l_r) > 0.01  # another car's axles


def test_lfbl_collect_tyre_writes_bags_their_mapping_config_and_the_simulators_logs(tmp_path):
    """The command end to end: the bag imports through the mapping written beside it, the config
    written there loads back to the drive's, the simulator's log is a readable lfbl log of the same
    drive, and a second run into the folder is refused unless told to overwrite."""
    out = tmp_path / "drives"
    argv = ["tyre", "--out", str(out), "--cars", "1", "--seed", "3", "--set", "seconds=6", "--quiet"]
    assert collect_main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["car_00", "config.toml", "direct", "import.toml"]
    config = load_config(TyreDrive, out / "config.toml")
    assert config == TyreDrive(cars=1, seconds=6.0, seed=3)
    mapping = load_config(ImportMap, out / "import.toml")
    assert mapping == bag_mapping(car_params(2))
    imported = import_recording("ros2", out / "car_00", mapping, tmp_path / "bag.mcap")
    simulated = read_log(out / "direct" / "car_00.mcap")
    assert imported["steps"] > 100 and simulated.steps.height > imported["steps"]
    assert simulated.plant_kind == read_log(tmp_path / "bag.mcap").plant_kind == "recorded"
    assert collect_main(argv) == 2  # the bag is there: refused, nothing simulated
    assert collect_main([*argv, "--overwrite"]) == 0


def test_the_bag_holds_each_stream_at_its_rate_with_jitter_and_a_dropout(recorded):
    by_topic: dict[str, list[float]] = {}
    with open(next((recorded["dir"] / "bag").glob("*.mcap")), "rb") as f:  # read by mcap-ros2-support
        for _, channel, _, message in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            stamp = message.header.stamp
            by_topic.setdefault(channel.topic, []).append(stamp.sec + 1e-9 * stamp.nanosec)
    rates = {topic: 1 / np.median(np.diff(sorted(t))) for topic, t in by_topic.items()}
    assert rates == pytest.approx({"/odom": 50.0, "/imu": 200.0, "/drive": 100.0}, rel=0.05)
    odom = np.diff(sorted(by_topic["/odom"]))
    assert odom.max() == pytest.approx((CONFIG.gap[1] - CONFIG.gap[0]) * CONFIG.seconds + 0.02, abs=0.025)
    assert 0.5e-3 < np.std(odom[odom < 0.1]) < 3e-3  # the stamps' jitter (1 ms on each stamp)


def test_the_bag_records_every_command_the_car_got(recorded):
    """The driver sends a command at /drive's rate and the car holds it: between two messages the car's
    command does not change, and each message holds the command of its step."""
    commands, streams = recorded["states"]["commands"][0], recorded["streams"]["commands"]
    period = round(1 / (CONFIG.command_rate * SIM_DT))
    sent = np.arange(0, len(commands), period)
    held = np.repeat(commands[sent], period, axis=0)[: len(commands)]
    np.testing.assert_array_equal(commands, held)
    np.testing.assert_array_equal(np.column_stack([streams["steer"], streams["accel"]]), commands[sent])


def test_the_drive_stays_on_its_tyres(recorded):
    """Bends up to 7.5 m/s² of lateral acceleration and brakes eased in them: no spin (the same driver
    braking at 5 m/s² there spins this car), yet the tyres slip."""
    x = recorded["states"]["x"][0]
    assert np.abs(x[:, 6]).max() < 0.2  # the slip angle at the centre of gravity
    p = car_params(2)
    rear_slip = 1 - p.R_w * x[:, 8] / np.maximum(x[:, 3] * np.cos(x[:, 6]), 0.1)
    assert np.abs(rear_slip).max() > 0.005  # the driven wheels do slip


def test_the_imu_measures_the_cars_acceleration_with_its_bias(recorded):
    imu, bias = recorded["streams"]["imu"], CONFIG.imu_bias
    assert np.mean(imu["ax"]) != pytest.approx(0.0, abs=0.01)
    x, t = recorded["states"]["x"][0], recorded["states"]["t"]
    speed_rate = np.gradient(x[:, 3], SIM_DT)  # along the path, a_x ≈ V̇ where the slip is small
    at = np.searchsorted(t, imu["t"]).clip(0, len(t) - 1)
    small_slip = np.abs(x[at, 6]) < 0.01
    assert np.median((imu["ax"] - speed_rate[at])[small_slip]) == pytest.approx(bias[0], abs=0.05)


def test_the_import_recovers_the_cars_states_through_its_geometry(recorded):
    log = read_log(recorded["dir"] / "drive.mcap")
    assert log.plant_kind == "recorded" and recorded["summary"]["episodes"] >= 1
    x = recorded["states"]["x"][0]
    moving = x[:, 3] > 2.0  # what the mapping's episodes keep
    imported = log.steps["x.V"].to_numpy()
    # the speed at the centre of gravity, from the rear axle's odometry through the car's geometry
    quantiles = [0.1, 0.5, 0.9]
    assert np.quantile(imported, quantiles) == pytest.approx(np.quantile(x[moving, 3], quantiles), rel=0.1)
    assert (
        log.steps["measured.accel_x"].is_not_null().all()
        and log.steps["measured.accel_y"].is_not_null().all()
    )


def test_the_mappings_smoothing_brings_the_imported_states_closer_to_the_cars(recorded, tmp_path):
    """The mapping's Savitzky–Golay window over the odometry: the imported speed and yaw rate lie
    closer to the car's true ones (each step matched to the car's nearest position, 5 ms apart) than
    the same bag imported without it."""
    from scipy.spatial import cKDTree

    x = recorded["states"]["x"][0]
    mapping = load_config(ImportMap, MAP, [])
    assert mapping.align.smooth > 0
    import_recording("ros2", recorded["dir"] / "bag", exact_mapping(mapping), tmp_path / "raw.mcap")

    def errors(path) -> np.ndarray:
        steps = read_log(path).steps
        _, nearest = cKDTree(x[:, :2]).query(steps.select(["x.p_x", "x.p_y"]).to_numpy())
        # the single-track state's speed (3) and yaw rate (5) at the centre of gravity
        wrong = steps.select(["x.V", "measured.yaw_rate"]).to_numpy() - x[nearest][:, [3, 5]]
        return np.sqrt(np.mean(wrong**2, axis=0))

    smoothed, raw = errors(recorded["dir"] / "drive.mcap"), errors(tmp_path / "raw.mcap")
    assert (smoothed < 0.85 * raw).all(), (smoothed, raw)


def test_the_simulators_own_log_of_the_drive_holds_its_true_states(recorded, tmp_path):
    """The lfbl log written beside the bag from the simulator's states (``--direct``): through the
    same mapping less its smoothing, its speed at the centre of gravity is the plant's to rounding at
    every step it keeps, and its IMU features are the car's unbiased accelerations."""
    from collectors.recorded.import_log import write_recording
    from collectors.recorded.tyre_drive import true_recording

    states = recorded["states"]
    mapping = exact_mapping(load_config(ImportMap, MAP, []))
    write_recording(
        true_recording(states, 0), "ros2", recorded["dir"] / "bag", mapping, tmp_path / "sim.mcap"
    )
    steps = read_log(tmp_path / "sim.mcap").steps
    on_grid = states["x"][0][::4, 3]  # the plant's speed at the 50 Hz grid times (every 4th step)
    nearest = np.abs(steps["x.V"].to_numpy()[:, None] - on_grid[None, :]).min(axis=1)
    # the mapping's geometry is the car's to 4 decimals, so V at the centre of gravity is the plant's
    # to about 1e-4 of the yaw rate (no noise, no bias, no jitter: the odometry's noise alone is 0.02)
    assert np.quantile(nearest, 0.99) < 1e-3
    assert steps.height > recorded["summary"]["steps"]  # nothing dropped out, nothing stale


def test_the_multi_body_car_is_recorded_and_imported_the_same_way(tmp_path):
    """The same driver and recording on the multi-body model: the bag imports through the same
    mapping (its speeds the car's), the body rolls in the bends, a few degrees at most, and the
    simulator's own log holds the car's speed at the centre of gravity."""
    from collectors.recorded.import_log import write_recording
    from collectors.recorded.tyre_drive import true_recording

    config = TyreDrive(cars=1, seconds=6.0, seed=3, model="mb")
    states = drive(config)
    x, car = states["x"][0], states["car"]
    assert x.shape[1] == 29 and np.isfinite(x).all()
    assert 0.003 < np.abs(x[:, 6]).max() < np.radians(5)  # the body's roll
    write_bag(tmp_path / "bag", measurements(config, states, 0))
    mapping = load_config(ImportMap, MAP, [])
    import_recording("ros2", tmp_path / "bag", mapping, tmp_path / "drive.mcap")
    speed = car.planar(x)["v"]
    imported = read_log(tmp_path / "drive.mcap").steps["x.V"].to_numpy()
    assert np.median(imported) == pytest.approx(np.median(speed[speed > 2.0]), rel=0.1)
    write_recording(
        true_recording(states, 0), "ros2", tmp_path / "bag", exact_mapping(mapping), tmp_path / "sim.mcap"
    )
    exact = read_log(tmp_path / "sim.mcap").steps["x.V"].to_numpy()
    assert np.quantile(np.abs(exact[:, None] - speed[None, ::4]).min(axis=1), 0.99) < 1e-3
