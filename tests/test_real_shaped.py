"""Synthetic drives shaped like a real racecar's log (a heading read across the ±π wrap, an actuator lag
the kinematic model lacks, measured signals beyond the state, pedals): the importer's repairs and
extras, and learners that never end worse than the nominal model without saying so."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from numpy.testing import assert_allclose

from collectors.control.features import FEEDBACK_FEATURES
from collectors.recorded.cli import main as import_main
from collectors.recorded.import_log import import_recording
from collectors.recorded.mapping import ImportMap
from collectors.recorded.outliers import repair_outliers
from collectors.recorded.series import Series
from collectors.recorded.synthetic import SyntheticDrive, drive, measurements, write_csv
from learners.direct_model import DEFAULT_INPUTS, DirectConfig
from learners.lstsq import LstsqConfig
from learners.run_learner import exported_controller, gain_warnings, nominal_warnings, run_direct, run_lstsq
from lfbl_data import read_log
from lfbl_data.config import load_config
from lfbl_data.files import json_safe
from tests.helpers import ROOT

CSV_MAP = ROOT / "examples" / "import" / "racecar_csv.toml"
LAGGED = SyntheticDrive(seconds=90.0, stop=(40.0, 42.0), gap=(60.0, 60.5), seed=4)


def _lagged_csv(path: Path, glitch: bool = True) -> Path:
    """The synthetic drive whose acceleration reaches the car one step after the log says it was sent
    (an actuator lag), its heading offset so that it crosses ±π, with one heading sample read wrong
    there (a real log's glitch), and a measured acceleration column the mapping may add."""
    states = drive(LAGGED)
    recorded = measurements(LAGGED, states)
    commands = recorded["commands"]
    applied = states["u"][:, 0]
    commands["accel"] = np.repeat(np.r_[applied[1:], applied[-1]], 2)  # logged one step early
    odom = recorded["odom"]
    turn = np.pi - 0.05  # the whole drive turned, so that its heading crosses ±π
    c, s = np.cos(turn), np.sin(turn)
    odom["x"], odom["y"] = c * odom["x"] - s * odom["y"], s * odom["x"] + c * odom["y"]
    odom["yaw"] = np.mod(odom["yaw"] + turn + np.pi, 2 * np.pi) - np.pi
    if glitch:
        crossing = int(np.flatnonzero(np.abs(np.diff(odom["yaw"])) > np.pi)[0])
        odom["yaw"][crossing] = odom["yaw"][crossing] - 0.6
    odom["ax_meas"] = np.gradient(odom["vx"], odom["t"])
    write_csv(path, recorded)
    return path


def _import(tmp_path: Path, *overrides: str, glitch: bool = True) -> dict:
    mapping = load_config(ImportMap, CSV_MAP, list(overrides))
    source = _lagged_csv(tmp_path / "drive.csv", glitch)
    return import_recording("csv", source, mapping, tmp_path / "drive.mcap", overwrite=True)


def test_a_heading_read_across_the_wrap_is_repaired_and_counted():
    t = np.arange(50) * 40_000_000
    heading = np.mod(np.pi - 0.1 + 0.01 * np.arange(50) + np.pi, 2 * np.pi) - np.pi
    heading[12] = heading[12] - 0.56  # Putnam's CSV: −2.58 between −3.137 and +3.137
    position = 0.5 * np.arange(50.0)
    position[30] += 0.8  # a position fix that jumps and returns
    t_gap = t.copy()
    t_gap[40:] += 2_000_000_000  # a dropout: the samples either side are no spike
    signals = {
        "heading": Series(t, heading),
        "position_x": Series(t_gap, np.r_[position[:40], position[40:] + 30.0]),
    }
    repaired, counts = repair_outliers(signals, threshold=8.0)
    assert counts == {"heading": 1, "position_x": 1}
    wrapped = np.mod(np.pi - 0.1 + 0.01 * 12 + np.pi, 2 * np.pi) - np.pi
    assert repaired["heading"].values[12] == pytest.approx(wrapped, abs=1e-9)
    assert repaired["position_x"].values[30] == pytest.approx(15.0)
    assert repaired["position_x"].values[39] == signals["position_x"].values[39]


def test_the_import_repairs_glitches_and_says_so(tmp_path):
    summary = _import(tmp_path)
    assert summary["outliers_repaired"].get("heading") == 1
    assert any("one-sample spikes" in w for w in summary["warnings"])
    log = read_log(tmp_path / "drive.mcap")
    assert json.loads(log.run.extra["outliers_repaired"])["heading"] == 1
    (tmp_path / "keep").mkdir()
    assert _import(tmp_path / "keep", "outliers.repair=false")["outliers_repaired"] == {}


def test_the_measured_group_holds_the_signals_and_previous_inputs(tmp_path):
    _import(tmp_path, 'signals.accel_x={field = "ax_meas", unit = "m/s^2"}')
    log = read_log(tmp_path / "drive.mcap")
    steps = log.steps
    assert steps["measured.accel_x"].null_count() == 0
    assert steps["measured.wheel_fl"].null_count() == steps.height  # not mapped: absent
    previous = steps.select(pl.col("u.accel").shift(1).over("episode")).to_series()
    first = steps["step"] == 0
    assert_allclose(steps["measured.prev_accel"].filter(~first), previous.filter(~first))
    assert_allclose(steps["measured.prev_accel"].filter(first), steps["u.accel"].filter(first))
    assert_allclose(steps["measured.beta_velocity"], steps["x.beta"])


def test_the_steering_slip_angle_becomes_the_state_beta(tmp_path):
    _import(tmp_path, 'beta="steering"')
    steps = read_log(tmp_path / "drive.mcap").steps
    assert_allclose(steps["x.beta"], steps["measured.beta_steering"])
    assert not np.allclose(steps["x.beta"], steps["measured.beta_velocity"])


def test_the_previous_input_explains_an_actuator_lag_but_is_not_read_by_default(tmp_path):
    """With the acceleration logged one step before the car gets it, a direct correction that reads
    the previous inputs cuts far more of the held-out loss than the default inputs, and says, before
    anyone drives it, that it feeds back on its own commands; the default (every measured signal
    but the car's own commands) reads none of them and still beats the nominal without a warning: its
    law drives the lagged input about 3× as hard (a one-step fit finds it weak), but below the gain
    bound its correction file records; held to a lower bound, its polish onto the bound is left out;
    a law at the bound its file declares warns."""
    _import(tmp_path)
    quick = DirectConfig(max_epochs=40, hidden_units=(32, 32))
    default = run_direct(quick, tmp_path / "drive.mcap", tmp_path / "default", quiet=True)
    previous = dataclasses.replace(quick, inputs=(*DEFAULT_INPUTS, "prev_accel", "prev_slip_rate"))
    with_previous = run_direct(previous, tmp_path / "drive.mcap", tmp_path / "previous", quiet=True)
    read_by_default = json.loads((tmp_path / "default" / "correction.json").read_text())["features"]
    assert not set(read_by_default) & set(FEEDBACK_FEATURES) and "yaw_rate" in read_by_default
    assert default["loss_cut"]["learned"] > 0
    assert default["warnings"] == []
    bound = json.loads((tmp_path / "default" / "correction.json").read_text())["gain_bound"]
    assert bound == pytest.approx(np.exp(quick.gain_range))
    # held to 1.65× where the fit wants about 3×: the polish that would put the law onto its bound is
    # left out, and the law its best epoch gives (off the bound) needs no warning
    held_config = dataclasses.replace(quick, gain_range=0.5)
    held = run_direct(held_config, tmp_path / "drive.mcap", tmp_path / "held", quiet=True)
    assert held["training"]["polish_onto_bound"] and held["warnings"] == []
    # a law at the bound its correction file declares says so
    shutil.copytree(tmp_path / "default", tmp_path / "declared")
    declared = tmp_path / "declared" / "correction.json"
    declared.write_text(json.dumps(json.loads(declared.read_text()) | {"gain_bound": 1.5}))
    log = read_log(tmp_path / "drive.mcap")
    (at_bound,) = gain_warnings(exported_controller(log, declared), log, declared)
    assert at_bound.startswith("the law sits at its input-gain bound (1.5× the nominal's) on ")
    assert with_previous["loss_cut"]["learned"] > default["loss_cut"]["learned"] + 0.2
    feedback = [w for w in with_previous["warnings"] if w.startswith("the correction reads prev_accel")]
    assert len(feedback) == 1 and "feeds back" in feedback[0]


def test_pedals_are_fitted_on_training_episodes_and_scored_on_held_out_ones(tmp_path, capsys):
    states = drive(LAGGED)
    recorded = measurements(LAGGED, states)
    rng = np.random.default_rng(0)
    throttle = recorded["commands"]["throttle"]
    recorded["commands"]["throttle"] = throttle + rng.normal(0, 0.3, len(throttle))  # a weak pedal signal
    write_csv(tmp_path / "drive.csv", recorded)
    (tmp_path / "map.toml").write_text(
        CSV_MAP.read_text().replace(
            'accel = { field = "accel", unit = "m/s^2" }',
            'throttle = { field = "throttle_pct", unit = "%" }\nbrake = { field = "brake", unit = "1" }',
        )
    )
    args = ["csv", str(tmp_path / "drive.csv"), "--map", str(tmp_path / "map.toml")]
    code = import_main([*args, "--out", str(tmp_path / "d.mcap"), "--json"])
    out = capsys.readouterr()
    assert code == 0
    summary = json.loads(out.out)  # pure JSON, numpy counts included
    fit = summary["pedal_map"]
    assert fit["heldout_r2"] is not None and fit["heldout_r2"] < 0.8
    assert any("held-out acceleration's variance" in w for w in summary["warnings"])
    assert "held-out acceleration" in out.err


def test_numpy_numbers_are_json_numbers():
    assert json.dumps(json_safe({"n": np.int64(3), "x": np.float32(0.5), "bad": np.float64("nan")})) == (
        '{"n": 3, "x": 0.5, "bad": null}'
    )


def test_a_learner_worse_than_the_nominal_model_is_warned_about(tmp_path):
    assert nominal_warnings({"heldout_loss": {"nominal": 1.0, "learned": 0.5}}) == []
    [warning] = nominal_warnings({"heldout_loss": {"nominal": 1.0, "learned": 3.0}})
    assert "worse than the nominal model" in warning and "3×" in warning
    _import(tmp_path)
    evaluation = run_lstsq(LstsqConfig(), tmp_path / "drive.mcap", tmp_path / "lstsq", quiet=True)
    written = json.loads((tmp_path / "lstsq" / "evaluation.json").read_text())
    worse = evaluation["heldout_loss"]["learned"] > evaluation["heldout_loss"]["nominal"]
    assert any("worse than the nominal" in w for w in written["warnings"]) == worse
    assert 0 < written["fit"]["min_det_ratio"] <= written["fit"]["median_det_ratio"]


def test_import_log_can_map_a_column_the_first_import_did_not(tmp_path):
    _import(tmp_path)
    remapped = load_config(ImportMap, CSV_MAP, ['signals.accel_x={field = "ax_meas", unit = "m/s^2"}'])
    import_recording("log", tmp_path / "drive.mcap", remapped, tmp_path / "again.mcap")
    steps = read_log(tmp_path / "again.mcap").steps
    assert steps["measured.accel_x"].null_count() == 0


def test_an_implied_v_that_does_not_solve_the_law_is_warned_about(tmp_path):
    """A residual correction whose law the Newton steps cannot invert (Δu jumps with v): the count of
    unsolved held-out steps is in the scores and in a warning, not a silent number."""
    from collectors.control.controller import LinearizingController
    from learners.evaluate import controller_of, model_of, split_episodes
    from learners.offline import offline_scores

    _import(tmp_path)
    log = read_log(tmp_path / "drive.mcap")
    model, config = model_of(log), controller_of(log)
    jumpy = LinearizingController(model, config, residual=lambda x, v: 5.0 * np.sign(v))
    heldout = split_episodes(log, 0.2, 0)[1]
    nominal = LinearizingController(model, config)
    scores, _ = offline_scores({"nominal": nominal, "learned": jumpy}, heldout, log.episodes, log.dt)
    assert scores["implied_v_unsolved"]["nominal"]["steps"] == 0
    assert scores["implied_v_unsolved"]["learned"]["steps"] > 0
    assert scores["heldout_episodes"] == sorted(set(heldout["episode"].to_list()))
    assert any("did not converge" in w for w in nominal_warnings(scores))


def test_no_controller_goes_below_the_floor(fixture_log):
    """The floor is the least loss of any virtual input, per step: at or below the logged loss on
    every step of a simulated log, and well below it on average."""
    from learners.offline import floor_losses
    from lfbl_data.linear import lfbl_loss

    log = read_log(fixture_log)
    floor = floor_losses(log.steps, log.episodes, log.dt)
    logged = lfbl_loss(log.steps, log.episodes, log.dt)
    finite = np.isfinite(logged)
    assert (floor[finite] <= logged[finite] * (1 + 1e-9)).all()
    assert floor[finite].mean() < 0.5 * logged[finite].mean()


def test_the_report_marks_a_learner_worse_than_the_nominal():
    from analysis.recorded_report import recorded_markdown

    spread = {"median": 1.0, "std": 0.1, "min": 0.9, "max": 1.1, "step_trimmed_mean": 0.9}
    metrics = {
        "log": "drive.mcap",
        "heldout_steps": 100,
        "speed_range": [1.0, 2.0],
        "open_loop_steps": 25,
        "heldout_loss": {"nominal": 1.0, "good": 0.5, "bad": 3.0},
        "loss_cut": {"good": 0.5, "bad": -2.0},
        "open_loop_error": {"nominal": 1.0, "good": 0.4, "bad": 2.0},
        "episode_loss": {"nominal": spread, "good": spread, "bad": spread},
        "heldout_episodes": [3, 7],
        "floor_loss": 0.25,
        "best": "good",
        "still_wrong": [],
    }
    lines = recorded_markdown(metrics)
    [bad] = [line for line in lines if line.startswith("| bad |")]
    [good] = [line for line in lines if line.startswith("| good |")]
    assert "3× the nominal's: **worse than nominal**" in bad and "worse" not in good
    assert any("Held-out episodes: 3, 7." in line for line in lines)
    assert any("0.25× the nominal's" in line for line in lines)
