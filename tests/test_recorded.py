"""Recorded plants: ROS 2 bags and CSV logs of a synthetic car with a known mismatch, imported and
learned from; bad mappings refused in one line."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mcap.reader import SeekingReader
from numpy.testing import assert_allclose

from collectors.control.corrections import load_correction
from collectors.control.features import STRUCTURED_FEATURES
from collectors.plants.registry import PLANTS, plant_kind
from collectors.recorded.cli import main as import_main
from collectors.recorded.import_log import import_recording
from collectors.recorded.mapping import ImportMap
from collectors.recorded.synthetic import (
    EPOCH_NS,
    SENSOR_X,
    SyntheticDrive,
    drive,
    exact_correction,
    measurements,
    write_bag,
    write_csv,
)
from learners.lstsq import LstsqConfig
from learners.run_learner import run_lstsq
from lfbl_data import read_log
from lfbl_data.config import ConfigError, load_config
from lfbl_data.schema import columns
from tests.helpers import ROOT, check_against_schemas
from tests.test_foxglove import parse_like_foxglove

EXAMPLES = ROOT / "examples" / "import"
CSV_MAP = EXAMPLES / "racecar_csv.toml"
ROS_MAP = EXAMPLES / "ros2_odometry_ackermann.toml"
DRIVE = SyntheticDrive()


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> dict:
    """The synthetic drive as a CSV, an MCAP bag and a sqlite3 bag, and its true states."""
    d = tmp_path_factory.mktemp("recorded")
    states = drive(DRIVE)
    recorded = measurements(DRIVE, states)
    write_csv(d / "drive.csv", recorded)
    write_bag(d / "bag_mcap", recorded, "mcap")
    write_bag(d / "bag_db3", recorded, "sqlite3")
    return {"dir": d, "states": states}


def _import(kind: str, source: Path, map_path: Path, out: Path, *overrides: str) -> dict:
    mapping = load_config(ImportMap, map_path, list(overrides))
    return import_recording(kind, source, mapping, out, overwrite=True)


@pytest.fixture(scope="module")
def imported(sources) -> dict[str, Path]:
    d = sources["dir"]
    _import("csv", d / "drive.csv", CSV_MAP, d / "csv.mcap")
    _import("ros2", d / "bag_mcap", ROS_MAP, d / "mcap.mcap")
    _import("ros2", d / "bag_db3", ROS_MAP, d / "db3.mcap")
    return {k: d / f"{k}.mcap" for k in ("csv", "mcap", "db3")}


def test_csv_and_both_bag_formats_import_to_the_same_steps(imported):
    logs = {k: read_log(p) for k, p in imported.items()}
    names = [*columns("x"), *columns("u"), *columns("v"), *columns("y"), *columns("ydot")]
    frames = {k: log.steps.select(names).to_numpy() for k, log in logs.items()}
    assert_allclose(frames["db3"], frames["mcap"], rtol=0, atol=0)
    # AckermannDrive's fields are float32: the bag's commands differ from the CSV's in the 7th digit.
    assert_allclose(frames["mcap"], frames["csv"], rtol=1e-5, atol=1e-5)
    assert_allclose(_log_times(logs["mcap"], EPOCH_NS), _log_times(logs["csv"]), atol=1e-9)
    assert all(log.plant_kind == "recorded" for log in logs.values())


def test_imported_states_and_inputs_are_the_plants_own(sources, imported):
    """x at the reference point (the odometry sits 1 m behind it), within the sensors' noise; the
    applied u exactly as commanded; episodes cut at the stop and at the odometry gap."""
    log = read_log(imported["csv"])
    states = sources["states"]
    index = np.round(_log_times(log) / DRIVE.dt).astype(int)
    truth = states["x"][index]
    x = log.steps.select(columns("x")).to_numpy()
    assert_allclose(x[:, :2], truth[:, :2], atol=5e-3)  # 0.5 mm position + 1 m × 0.3 mrad heading noise
    assert_allclose(x[:, 3], truth[:, 3], atol=0.02)
    assert_allclose(x[:, 4], truth[:, 4], atol=0.03)  # (3 mm/s + 1 m × 2 mrad/s) / V at V = 0.5 m/s
    u = log.steps.select(columns("u")).to_numpy()
    assert_allclose(u, states["u"][index], atol=1e-9)
    times = _log_times(log)
    for start, end in (DRIVE.stop, DRIVE.gap):  # (the car needs 1.2 s to brake below min_speed)
        assert not ((times > start + 1.3) & (times < end - 0.1)).any()
    assert log.episodes.height >= 5 and (log.episodes["steps"] <= 20 / DRIVE.dt).all()  # max_duration 20 s


def _log_times(log, epoch_ns: int = 0) -> np.ndarray:
    """Seconds since the drive's start of each step, from the episode starts the import records (the
    CSV's clock starts at the drive's start, the bags' at ``EPOCH_NS``)."""
    starts = np.asarray(json.loads(log.run.extra["episode_start_ns"])) - epoch_ns
    return starts[log.steps["episode"].to_numpy()] / 1e9 + log.steps["t"].to_numpy()


def test_least_squares_recovers_the_plants_l_r_and_cuts_the_heldout_loss(tmp_path, imported):
    evaluation = run_lstsq(LstsqConfig(seed=1), imported["mcap"], tmp_path / "lstsq", quiet=True)
    correction = load_correction(tmp_path / "lstsq" / "correction.json")
    # Δβ's slip-rate row holds −V sin β (1/l_r,plant − 1/l_r,model) (k_b = 1).
    weight = correction.offset[1, STRUCTURED_FEATURES.index("V_sin_beta")]
    l_r = 1.0 / (1.0 / DRIVE.geometry.l_r - weight)
    assert l_r == pytest.approx(DRIVE.plant.l_r, rel=0.05)
    log = read_log(imported["mcap"])
    x = log.steps.select(columns("x")).to_numpy()
    d_offset, d_gain = correction(x)
    exact_offset, exact_gain = exact_correction(DRIVE, x)
    assert np.abs(d_gain - exact_gain).mean() < 0.15 * np.abs(exact_gain).mean()
    assert np.abs(d_offset[:, 0] - exact_offset[:, 0]).mean() < 0.15 * np.abs(exact_offset[:, 0]).mean()
    assert evaluation["loss_cut"]["learned"] > 0.9
    assert evaluation["open_loop_error"]["learned"] < 0.1 * evaluation["open_loop_error"]["nominal"]
    assert "e1_return" not in evaluation  # no simulator: nothing replayed


def test_a_pedal_map_fitted_on_the_log_turns_pedals_into_the_acceleration(tmp_path, sources):
    d = sources["dir"]
    text = CSV_MAP.read_text().replace(
        'accel = { field = "accel", unit = "m/s^2" }',
        'throttle = { field = "throttle_pct", unit = "%" }\nbrake = { field = "brake", unit = "1" }',
    )
    (tmp_path / "pedals.toml").write_text(text)
    summary = _import("csv", d / "drive.csv", tmp_path / "pedals.toml", tmp_path / "pedals.mcap")
    assert summary["pedal_map"]["r2"] > 0.95
    log = read_log(tmp_path / "pedals.mcap")
    # The map learns the car's achieved acceleration: k_a·a − c_d·V of the commanded a.
    index = np.round(_log_times(log) / DRIVE.dt).astype(int)
    states = sources["states"]
    achieved = DRIVE.plant.accel_gain * states["u"][index, 0] - DRIVE.plant.drag * states["x"][index, 3]
    assert np.abs(log.steps["u.accel"].to_numpy() - achieved).mean() < 0.1
    assert json.loads(log.run.extra["pedal_map"])["terms"][0] == "throttle"


def test_the_imported_log_opens_in_foxglove_with_its_raw_topics(imported):
    with open(imported["mcap"], "rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    for topic, embedded in schemas.items():
        if embedded.encoding == "jsonschema":
            parse_like_foxglove(json.loads(embedded.data), topic)
    raw = {t: s.name for t, s in schemas.items() if t.startswith("/lfbl/raw/")}
    assert raw == {"/lfbl/raw/odom": "lfbl/msg/RawOdom", "/lfbl/raw/drive": "lfbl/msg/RawDrive"}  # one each
    decoded = check_against_schemas(imported["mcap"])  # the raw topics by mcap-ros2-support too
    seen = {topic: len(values) for topic, values in decoded.items()}
    assert {"/lfbl/raw/odom", "/lfbl/raw/drive", "/lfbl/pose", "/lfbl/path", "/lfbl/step"} <= set(seen)
    assert seen["/lfbl/measured"] == seen["/lfbl/step"]
    odom = decoded["/lfbl/raw/odom"][0]  # a bag's own paths: Foxglove plots /lfbl/raw/odom.twist.twist…
    assert {"x", "y", "z", "w"} <= set(dir(odom.pose.pose.orientation)) and odom.twist.twist.linear.x > 0
    assert seen["/lfbl/raw/odom"] == 6001 - 50  # every odometry message the bag held, the gap left out
    from tests.test_cdr import assert_raw_topics_match_lfbl, assert_rows_match_read_log

    assert assert_rows_match_read_log(imported["mcap"]) == {"/lfbl/step", "/lfbl/measured"}
    assert assert_raw_topics_match_lfbl(imported["mcap"]) == {"/lfbl/raw/odom", "/lfbl/raw/drive"}


def test_the_import_is_fast_for_ten_thousand_samples(tmp_path):
    config = dataclasses.replace(DRIVE, seconds=200.0)  # 10,000 odometry and 20,000 command samples
    write_csv(tmp_path / "long.csv", measurements(config, drive(config)))
    summary = _import("csv", tmp_path / "long.csv", CSV_MAP, tmp_path / "long.mcap")
    assert summary["samples"]["position_x"] >= 9_900
    assert summary["seconds"] < 10  # a generous bound for a loaded CI machine; measured ≈ 0.5 s


def test_the_registry_names_each_plant_and_how_it_is_scored():
    assert {k: p.evaluation for k, p in PLANTS.items()} == {
        "bicycle": "replay",
        "carracing": "drive",
        "tyre": "offline",
        "recorded": "offline",
    }
    assert plant_kind("bicycle").simulated and not plant_kind("recorded").simulated
    tyre = plant_kind("tyre")  # its bags are imported as a recorded car's
    assert tyre.config_class().__name__ == "TyreDrive" and tyre.collect_function().__name__ == "collect_tyre"
    with pytest.raises(ValueError, match="plant kind is 'hovercraft'"):
        plant_kind("hovercraft")


def test_a_sweep_runs_on_a_recorded_log(tmp_path, imported):
    from learners.sweep_engines import run_sweep

    shutil.copy(imported["csv"], tmp_path / "rec.mcap")
    (tmp_path / "s.toml").write_text(
        'learner = "lstsq"\nlog = "rec.mcap"\nseeds = [0, 1]\n[grid]\nridge = [0.0, 1e-6]\n'
    )
    trials = run_sweep(tmp_path / "s.toml", tmp_path / "sw", "local", 1, False, False)
    assert trials["status"].to_list() == ["ok"] * 4
    assert (trials["gap_closed_heldout_loss"] > 0.8).all()
    assert trials["gap_closed_e1_return"].is_null().all()


def invoke(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            code = import_main(argv)
        except SystemExit as exit_:
            code = exit_.code
    return code, err.getvalue()


BAD_MAPPINGS = [
    ("missing column", "csv", ('field = "vx"', 'field = "speed_x"'), "column 'speed_x'"),
    ("wrong unit", "csv", ('unit = "deg/s"', 'unit = "rpm"'), "yaw_rate.unit is 'rpm'"),
    (
        "missing topic",
        "ros2",
        ('topic = "/drive", field = "drive.steering_angle"', 'topic = "/cmd", field = "x"'),
        "topic '/cmd'",
    ),
    ("missing field", "ros2", ("drive.acceleration", "drive.accel"), "'accel' is not one of"),
    (
        "quaternion as a number",
        "ros2",
        ('orientation", unit = "quaternion"', 'orientation", unit = "rad"'),
        "is a quaternion",
    ),
    ("no geometry", "csv", ("l_r = 1.0 ", "# l_r"), "vehicle.l_r and vehicle.l_f"),
    ("no commands", "csv", ('accel = { field = "accel", unit = "m/s^2" }', ""), "neither signals.accel"),
    ("unknown key", "csv", ("min_speed", "min_sped"), "unknown config key 'episodes.min_sped'"),
    ("never moving", "csv", ("min_speed = 0.5", "min_speed = 900.0"), "no episode of at least"),
]


@pytest.mark.parametrize(("name", "kind", "edit", "expected"), BAD_MAPPINGS, ids=[b[0] for b in BAD_MAPPINGS])
def test_a_bad_mapping_gets_one_clear_line(name, kind, edit, expected, sources, tmp_path):
    d = sources["dir"]
    text = (CSV_MAP if kind == "csv" else ROS_MAP).read_text()
    assert edit[0] in text, name
    (tmp_path / "map.toml").write_text(text.replace(edit[0], edit[1], 1))
    source = d / ("drive.csv" if kind == "csv" else "bag_mcap")
    code, err = invoke(
        [kind, str(source), "--map", str(tmp_path / "map.toml"), "--out", str(tmp_path / "o.mcap")]
    )
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert expected in err, err
    assert not (tmp_path / "o.mcap").exists() and not (tmp_path / "o.mcap.part").exists()


def _csv_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    import csv

    rows = list(csv.reader(path.open()))
    return rows[0], rows[1:]


def _csv_with(source: Path, out: Path, edit) -> Path:
    """The CSV with ``edit(header, row_index, row)`` applied to each data row."""
    import csv

    header, rows = _csv_rows(source)
    with out.open("w", newline="") as f:
        csv.writer(f).writerows([header, *(edit(header, i, list(r)) for i, r in enumerate(rows))])
    return out


def _one_cell(header, i, row):
    if i == 700 and row[header.index("vx")]:
        row[header.index("vx")] = "n/a"
    return row


def _column(name, value):
    return lambda header, i, row: [value(c) if j == header.index(name) else c for j, c in enumerate(row)]


BAD_CSVS = [
    ("one n/a cell", _one_cell, "column 'vx' holds 1 cell(s) that are not numbers (e.g. 'n/a')"),
    (
        "every time stamp zero",
        _column("time_ms", lambda c: "0"),
        "share 1 time stamp(s); check that time.field",
    ),
    (
        "seconds mapped as ms",
        _column("time_ms", lambda c: str(float(c) / 1000)),
        "is the time column in s? set time.unit = 's'",
    ),
    (
        "a column of nan",
        _column("vx", lambda c: "nan"),
        "velocity_x has 0 usable sample(s): its column is empty",
    ),
]


def test_a_binary_file_given_as_a_csv_is_named_so(tmp_path):
    (tmp_path / "garbage.csv").write_bytes(np.random.default_rng(0).bytes(3000))
    code, err = invoke(
        ["csv", str(tmp_path / "garbage.csv"), "--map", str(CSV_MAP), "--out", str(tmp_path / "o.mcap")]
    )
    assert code == 2 and len(err.strip().splitlines()) == 1 and "is not a text file" in err, err


@pytest.mark.parametrize(("name", "edit", "expected"), BAD_CSVS, ids=[b[0] for b in BAD_CSVS])
def test_a_bad_csv_gets_one_line_that_names_its_problem(name, edit, expected, sources, tmp_path):
    source = _csv_with(sources["dir"] / "drive.csv", tmp_path / "bad.csv", edit)
    code, err = invoke(["csv", str(source), "--map", str(CSV_MAP), "--out", str(tmp_path / "o.mcap")])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert expected in err, err


def test_an_imported_log_cut_short_is_mapped_again_from_what_survives(imported, tmp_path):
    """Cut at 95 %: the raw topic's checked messages are imported, with a warning; cut at 60 %, before
    the raw topic, one line says so (not an MCAP parser's record length)."""
    data = imported["csv"].read_bytes()
    for share, ok in ((0.95, True), (0.6, False)):
        cut = tmp_path / f"cut{share}.mcap"
        cut.write_bytes(data[: int(len(data) * share)])
        code, err = invoke(
            ["log", str(cut), "--map", str(CSV_MAP), "--out", str(tmp_path / f"o{share}.mcap")]
        )
        if ok:
            assert code == 0 and "is cut short: the raw topics' messages that pass their checks" in err, err
            assert read_log(tmp_path / f"o{share}.mcap").steps.height > 0
        else:
            assert code == 2 and len(err.strip().splitlines()) == 1, err
            assert "cut short or damaged before its raw topic /lfbl/raw/csv" in err, err


def test_min_duration_over_max_duration_is_refused():
    with pytest.raises(ConfigError, match=r"min_duration 25\.0 s is over episodes\.max_duration 20\.0 s"):
        load_config(ImportMap, CSV_MAP, ["episodes.min_duration=25", "episodes.max_duration=20"])


def test_a_bag_without_commands_and_a_file_that_is_no_bag_get_one_clear_line(sources, tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from collectors.recorded.sources import typestore

    store = typestore()
    with Writer(tmp_path / "odom_only", version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
    code, err = invoke(
        ["ros2", str(tmp_path / "odom_only"), "--map", str(ROS_MAP), "--out", str(tmp_path / "o.mcap")]
    )
    assert code == 2 and "topic '/odom'" not in err and "'/drive'" in err, err
    (tmp_path / "notes.mcap").write_text("time,x\n0,1\n")
    code, err = invoke(
        ["ros2", str(tmp_path / "notes.mcap"), "--map", str(ROS_MAP), "--out", str(tmp_path / "o.mcap")]
    )
    assert code == 2 and "not a readable ROS 2 bag" in err and len(err.strip().splitlines()) == 1, err
    code, err = invoke(
        ["csv", str(sources["dir"] / "bag_mcap"), "--map", str(CSV_MAP), "--out", str(tmp_path / "o.mcap")]
    )
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def test_the_sensor_offset_moves_the_state_to_the_reference_point(tmp_path, sources):
    """Mapped with the odometry at the reference point (sensor_x = 0), the state sits 1 m behind."""
    d = sources["dir"]
    _import("csv", d / "drive.csv", CSV_MAP, tmp_path / "at_sensor.mcap", "vehicle.sensor_x=0.0")
    moved = read_log(tmp_path / "at_sensor.mcap").steps
    right = read_log(_import_default(d, tmp_path)).steps
    shift = moved.select(columns("y")).to_numpy() - right.select(columns("y")).to_numpy()
    psi = right["x.psi"].to_numpy()
    assert_allclose(shift, SENSOR_X * np.c_[np.cos(psi), np.sin(psi)], atol=1e-9)


def _import_default(d: Path, tmp_path: Path) -> Path:
    _import("csv", d / "drive.csv", CSV_MAP, tmp_path / "default.mcap")
    return tmp_path / "default.mcap"


def test_an_import_is_redone_from_the_logs_raw_topics_alone(tmp_path, imported):
    names = [*columns("x"), *columns("u"), *columns("v")]
    for kind, map_path in (("mcap", ROS_MAP), ("csv", CSV_MAP)):
        again = tmp_path / f"{kind}-again.mcap"
        _import("log", imported[kind], map_path, again)
        first, second = read_log(imported[kind]), read_log(again)
        assert_allclose(
            second.steps.select(names).to_numpy(), first.steps.select(names).to_numpy(), atol=1e-12
        )
        _import("log", again, map_path, tmp_path / f"{kind}-25hz.mcap", "align.rate=25.0")  # raw kept again
        assert read_log(tmp_path / f"{kind}-25hz.mcap").dt == pytest.approx(0.04)


def test_a_bag_import_keeps_every_number_of_its_topics_so_a_new_field_can_be_mapped_later(
    tmp_path, sources, imported
):
    """Imported without the yaw rate, the bag's log still holds /odom's every number: lfbl-import log
    maps twist.twist.angular.z from it, equal to an import of the bag with that field mapped."""
    text = ROS_MAP.read_text()
    line = next(x for x in text.splitlines() if x.startswith("yaw_rate ="))
    (tmp_path / "no_yaw.toml").write_text(text.replace(line + "\n", ""))
    first = tmp_path / "no_yaw.mcap"
    _import("ros2", sources["dir"] / "bag_mcap", tmp_path / "no_yaw.toml", first)
    _import("log", first, ROS_MAP, tmp_path / "again.mcap")
    again, direct = read_log(tmp_path / "again.mcap"), read_log(imported["mcap"])
    measured = direct.steps["measured.yaw_rate"].to_numpy()
    assert_allclose(again.steps["measured.yaw_rate"].to_numpy(), measured)
    assert not np.allclose(read_log(first).steps["measured.yaw_rate"].to_numpy(), measured)  # derived


def test_an_existing_output_is_refused_before_the_source_is_read(imported, tmp_path):
    out = tmp_path / "o.mcap"
    out.write_bytes(b"keep me")
    code, err = invoke(["log", str(imported["csv"]), "--map", str(CSV_MAP), "--out", str(out)])
    assert code == 2 and "already exists" in err and out.read_bytes() == b"keep me", err
    code, err = invoke(
        ["log", str(imported["csv"]), "--map", str(CSV_MAP), "--out", str(imported["csv"]), "--overwrite"]
    )
    assert code == 2 and "the source itself" in err, err


WRONG_UNITS = [
    ('signals.position_x.unit="mm"', "units of signals.position_*"),
    ("signals.accel.scale=100.0", "signals.accel reaches"),  # e.g. cm/s² read as m/s²
]
"""Mistakes no unit's factor explains: warned about, with the keys to look at."""


@pytest.mark.parametrize(("override", "expected"), WRONG_UNITS, ids=[w[0] for w in WRONG_UNITS])
def test_a_plausible_but_wrong_mapping_is_warned_about(tmp_path, sources, override, expected):
    summary = _import("csv", sources["dir"] / "drive.csv", CSV_MAP, tmp_path / "o.mcap", override)
    assert any(expected in w for w in summary["warnings"]), summary["warnings"]


WRONG_UNIT_NAMED = [
    ('signals.heading.unit="rad"', 'is heading in deg? set signals.heading.unit = "deg"'),  # degrees as rad
    ('signals.velocity_x.unit="km/h"', 'in m/s? set signals.velocity_x.unit = "m/s"'),  # m/s as km/h
    ('signals.yaw_rate.unit="rad/s"', 'is yaw_rate in deg/s? set signals.yaw_rate.unit = "deg/s"'),
    ("signals.yaw_rate.scale=-1.0", "its sign is flipped? set signals.yaw_rate.scale = -1"),
    (
        "signals.steering.scale=-1.0",
        "its sign is flipped (left is positive)? set signals.steering.scale = -1",
    ),
    ("vehicle.sensor_x=20.0", "vehicle.sensor_x = 20 m puts the measured point outside a car"),
    (
        'signals.velocity_frame="world"',
        '0° with velocities in the body frame: set signals.velocity_frame = "body"',
    ),
]
"""Mistakes a unit's factor explains (issue #40, item 1): refused in one line naming the unit and the
key, nothing written."""


@pytest.mark.parametrize(("override", "expected"), WRONG_UNIT_NAMED, ids=[w[0] for w in WRONG_UNIT_NAMED])
def test_a_unit_read_as_another_is_refused_naming_the_unit(tmp_path, sources, override, expected):
    out = tmp_path / "o.mcap"
    code, err = invoke(
        [
            "csv",
            str(sources["dir"] / "drive.csv"),
            "--map",
            str(CSV_MAP),
            "--out",
            str(out),
            "--set",
            override,
        ]
    )
    assert code == 2 and expected in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_the_right_mapping_gets_no_warning(imported):
    assert "import_warnings" not in read_log(imported["csv"]).run.extra
    assert "import_warnings" not in read_log(imported["mcap"]).run.extra


def test_a_csv_with_another_separator_is_named_and_then_read(tmp_path, sources):
    text = (sources["dir"] / "drive.csv").read_text().replace(",", ";")
    (tmp_path / "semi.csv").write_text(text)
    code, err = invoke(
        ["csv", str(tmp_path / "semi.csv"), "--map", str(CSV_MAP), "--out", str(tmp_path / "o.mcap")]
    )
    assert code == 2 and "set csv.separator = ';'" in err, err
    summary = _import("csv", tmp_path / "semi.csv", CSV_MAP, tmp_path / "o.mcap", 'csv.separator=";"')
    assert summary["steps"] > 5000


def test_a_csv_stamped_with_iso_date_times_imports_like_the_numbered_one(tmp_path, sources, imported):
    import polars as pl

    frame = pl.read_csv(sources["dir"] / "drive.csv")
    stamp = pl.datetime(2024, 5, 1, 12) + pl.duration(milliseconds=pl.col("time_ms"))
    frame.with_columns(stamp.dt.strftime("%Y-%m-%dT%H:%M:%S%.3fZ").alias("stamp")).drop("time_ms").write_csv(
        tmp_path / "dated.csv"
    )
    _import(
        "csv",
        tmp_path / "dated.csv",
        CSV_MAP,
        tmp_path / "d.mcap",
        'time.field="stamp"',
        'time.unit="datetime"',
    )
    names = [*columns("x"), *columns("u")]
    dated, numbered = read_log(tmp_path / "d.mcap"), read_log(imported["csv"])
    assert_allclose(dated.steps.select(names).to_numpy(), numbered.steps.select(names).to_numpy(), atol=1e-9)
    code, err = invoke(
        [
            "csv",
            str(tmp_path / "dated.csv"),
            "--map",
            str(CSV_MAP),
            "--out",
            str(tmp_path / "o.mcap"),
            "--set",
            'time.field="x"',
            "--set",
            'time.unit="datetime"',
        ]
    )
    assert code == 2 and "is not ISO 8601 date-times" in err, err


def test_without_velocities_the_positions_rate_stands_in(tmp_path, sources):
    text = "\n".join(line for line in CSV_MAP.read_text().splitlines() if not line.startswith("velocity_"))
    (tmp_path / "no_velocity.toml").write_text(text)
    out = tmp_path / "derived.mcap"
    _import("csv", sources["dir"] / "drive.csv", tmp_path / "no_velocity.toml", out, "align.smooth=15")
    log = read_log(out)
    index = np.round(_log_times(log) / DRIVE.dt).astype(int)
    error = np.abs(log.steps["x.V"].to_numpy() - sources["states"]["x"][index, 3])
    assert np.median(error) < 0.03 and error.max() < 0.2  # the largest at episodes' ends (the filter's edge)
    evaluation = run_lstsq(LstsqConfig(seed=1), out, tmp_path / "lstsq", quiet=True)
    assert evaluation["loss_cut"]["learned"] > 0.5  # noisier than measured velocities, still halved


def test_gps_longitude_and_latitude_are_projected_to_metres(tmp_path, sources, imported):
    import polars as pl

    from collectors.recorded.sources import EARTH_RADIUS

    lat0, lon0 = 48.0, 11.0  # the first sample is the projection's origin
    frame = pl.read_csv(sources["dir"] / "drive.csv")
    first = frame.drop_nulls("x").row(0, named=True)
    east, north = pl.col("x") - first["x"], pl.col("y") - first["y"]
    frame = frame.with_columns(
        (lon0 + np.degrees(east / (EARTH_RADIUS * np.cos(np.radians(lat0))))).alias("lon"),
        (lat0 + np.degrees(north / EARTH_RADIUS)).alias("lat"),
    )
    frame.write_csv(tmp_path / "gps.csv")
    overrides = ['signals.position_x.field="lon"', 'signals.position_x.unit="deg_lon"']
    overrides += ['signals.position_y.field="lat"', 'signals.position_y.unit="deg_lat"']
    _import("csv", tmp_path / "gps.csv", CSV_MAP, tmp_path / "gps.mcap", *overrides)
    gps, metres = read_log(tmp_path / "gps.mcap").steps, read_log(imported["csv"]).steps
    shift = np.array([first["x"], first["y"]])
    assert_allclose(
        gps.select(columns("y")).to_numpy() + shift, metres.select(columns("y")).to_numpy(), atol=1e-3
    )
    code, err = invoke(
        [
            "csv",
            str(tmp_path / "gps.csv"),
            "--map",
            str(CSV_MAP),
            "--out",
            str(tmp_path / "o.mcap"),
            "--set",
            overrides[1],
        ]
    )
    assert code == 2 and "go together" in err, err


def test_time_stamps_that_run_back_or_repeat_are_sorted_merged_and_named(tmp_path, sources):
    lines = (sources["dir"] / "drive.csv").read_text().splitlines()
    header, rows = lines[0], lines[1:]
    # a clock that jumps back 100 rows after row 1,000: those 100 stamps repeat, 99 come after a later one
    replayed = [header, *rows[:1000], *rows[900:]]
    (tmp_path / "jump.csv").write_text("\n".join(replayed) + "\n")
    summary = _import("csv", tmp_path / "jump.csv", CSV_MAP, tmp_path / "jump.mcap")
    # the commands are in every row, the odometry in every other one: one warning per pair of counts
    clock = {w.split(":")[0]: w for w in summary["warnings"] if "time stamp" in w}
    assert set(clock) == {
        "position_x, position_y, heading, velocity_x, velocity_y, yaw_rate",
        "steering, accel",
    }
    assert "99 samples came after a later time stamp" in clock["steering, accel"]
    assert "100 repeated an earlier one" in clock["steering, accel"]
    assert summary["steps"] > 5000  # the data itself is whole: the repeats hold the same values
    assert set(clock.values()) <= set(
        json.loads(read_log(tmp_path / "jump.mcap").run.extra["import_warnings"])
    )


def _edited_csv(tmp_path: Path, sources, name: str, column: str, edit) -> Path:
    """The synthetic drive's CSV with ``edit`` applied to one column (polars expression → expression)."""
    frame = pl.read_csv(sources["dir"] / "drive.csv", infer_schema_length=None)
    frame.with_columns(edit(pl.col(column)).alias(column)).write_csv(tmp_path / name)
    return tmp_path / name


def test_a_clock_that_starts_before_zero_is_shifted_and_the_steps_are_the_same(tmp_path, sources, imported):
    """A CSV timed from an event (negative times) imports as the same drive; MCAP's unsigned log
    times start at 0, so the whole clock moves by the amount named in the warning and the run record."""
    early = _edited_csv(tmp_path, sources, "early.csv", "time_ms", lambda t: t - 3_600_000.0)
    summary = _import("csv", early, CSV_MAP, tmp_path / "early.mcap")
    (shift,) = [w for w in summary["warnings"] if "clock starts" in w]
    log, reference = read_log(tmp_path / "early.mcap"), read_log(imported["csv"])
    moved = int(log.run.extra["clock_shift_ns"])
    assert moved > 3_600 * 10**9 - 10**9 and f"{moved / 1e9:.6g} s before 0" in shift
    assert log.steps.drop("t").equals(reference.steps.drop("t"))
    assert read_log(imported["csv"]).run.extra["clock_shift_ns"] == "0"


def test_a_steering_angle_beyond_a_quarter_turn_is_refused_in_one_line(tmp_path, sources):
    """Degrees declared as radians (or a scale off by 1,000) give angles no wheel reaches."""
    text = CSV_MAP.read_text().replace(
        'steering = { field = "steer_deg", unit = "deg" }', 'steering = { field = "steer_deg", unit = "rad" }'
    )
    assert text != CSV_MAP.read_text()
    (tmp_path / "map.toml").write_text(text)
    code, err = invoke(
        [
            "csv",
            str(sources["dir"] / "drive.csv"),
            "--map",
            str(tmp_path / "map.toml"),
            "--out",
            str(tmp_path / "o.mcap"),
        ]
    )
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "signals.steering reaches" in err and "degrees read as radians" in err
    assert not (tmp_path / "o.mcap").exists() and not (tmp_path / "o.mcap.part").exists()


def test_infinite_samples_are_dropped_and_counted(tmp_path, sources):
    rows = pl.int_range(pl.len())
    spiky = _edited_csv(
        tmp_path,
        sources,
        "spiky.csv",
        "accel",
        lambda a: pl.when(rows % 500 == 7).then(float("inf")).otherwise(a),
    )
    summary = _import("csv", spiky, CSV_MAP, tmp_path / "spiky.mcap")
    (warning,) = [w for w in summary["warnings"] if "±inf" in w]
    expected = pl.read_csv(tmp_path / "spiky.csv", infer_schema_length=None)["accel"].is_infinite().sum()
    assert warning.startswith(f"accel: {expected:,} samples were ±inf") and expected > 5


def test_csv_columns_named_like_a_real_cars_keep_their_names_for_lfbl_import_log(tmp_path, sources):
    """Columns named as the IAC logs name theirs ("vx(m/s)", "# time(s)") and two that differ only in
    case: the raw topic's ROS 2 fields are lower-case names two decoders that are not lfbl's read, each
    source name is its field's comment, and lfbl-import log maps the source's names again."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    frame = pl.read_csv(sources["dir"] / "drive.csv")
    names = {c: f"{c}({'ms' if c == 'time_ms' else 'u'})" for c in frame.columns}
    names["time_ms"] = "# time(ms)"
    renamed = frame.rename(names).with_columns(pl.col("x(u)").alias("X(u)") * 2)
    renamed.write_csv(tmp_path / "iac-like.csv")
    text = CSV_MAP.read_text().replace('field = "time_ms"', 'field = "# time(ms)"')
    for column in frame.columns:
        text = text.replace(f'field = "{column}"', f'field = "{names[column]}"')
    (tmp_path / "map.toml").write_text(text)
    first, again = tmp_path / "first.mcap", tmp_path / "again.mcap"
    _import("csv", tmp_path / "iac-like.csv", tmp_path / "map.toml", first)
    _import("log", first, tmp_path / "map.toml", again)
    every = [*columns("x"), *columns("u"), *columns("v")]
    assert_allclose(
        read_log(again).steps.select(every).to_numpy(), read_log(first).steps.select(every).to_numpy()
    )
    with open(first, "rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    (sch,) = [summary.schemas[c.schema_id] for c in summary.channels.values() if c.topic == "/lfbl/raw/csv"]
    text = sch.data.decode()
    assert "float64 vx_u  # vx(u)" in text and "float64 x_u_2  # X(u)" in text
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(text, sch.name))
    by_mcap_ros2 = check_against_schemas(first)["/lfbl/raw/csv"]
    with open(first, "rb") as f:
        from mcap.reader import make_reader

        messages = [m for _, c, m in make_reader(f).iter_messages(topics=["/lfbl/raw/csv"])]
    rows = renamed.filter(pl.col("# time(ms)").is_not_null())
    for i in (0, 1, len(messages) - 1):
        value = store.deserialize_cdr(messages[i].data, sch.name)
        expected = rows.row(i, named=True)
        for source, field in (("x(u)", "x_u"), ("X(u)", "x_u_2"), ("accel(u)", "accel_u")):
            want = np.nan if expected[source] is None else expected[source]
            assert_allclose([getattr(value, field), getattr(by_mcap_ros2[i], field)], [want, want])


def test_a_recovered_import_keeps_its_raw_topics_mappable(imported, tmp_path):
    """recover keeps each raw channel's field list (its metadata), so lfbl-import log maps the
    recovered log as it maps the original."""
    from lfbl_data.recover import recover

    recover(imported["mcap"], tmp_path / "recovered.mcap")
    _import("log", tmp_path / "recovered.mcap", ROS_MAP, tmp_path / "again.mcap")
    every = [*columns("x"), *columns("u"), *columns("v")]
    first, again = read_log(imported["mcap"]), read_log(tmp_path / "again.mcap")
    assert_allclose(again.steps.select(every).to_numpy(), first.steps.select(every).to_numpy(), atol=1e-12)


def test_an_earlier_logs_json_raw_topic_reads_back_as_columns():
    """The first format-3 logs (and formats 1–2) hold raw topics as JSON: a field a message leaves
    out (an empty CSV cell) is NaN there, a quaternion object four columns."""
    import orjson
    from mcap.records import Channel

    from collectors.recorded.sources import _raw_topic

    channel = Channel(id=20, topic="/lfbl/raw/odom", message_encoding="json", schema_id=1, metadata={})
    messages = [
        {"twist": {"linear": {"x": 1.5}}, "pose": {"orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}},
        {"pose": {"orientation": {"x": 0, "y": 0, "z": 1, "w": 0}}},
    ]
    raw = _raw_topic(channel, np.array([1, 2]), [orjson.dumps(m) for m in messages])
    assert raw.name == "odom"
    assert_allclose(raw.values["twist.linear.x"], [1.5, np.nan])
    assert_allclose(raw.values["pose.orientation"], [[0, 0, 0, 1], [0, 0, 1, 0]])
