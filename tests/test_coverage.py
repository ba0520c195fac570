"""Know before you drive: a correction's coverage of its data, and the warning on features that feed
back on the law's own commands (issue #38)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

from collectors.control.controller import ControllerConfig, LinearizingController
from collectors.control.corrections import (
    CorrectionFileError,
    LinearStructuredCorrection,
    WeightedStructured,
    learned_controller,
    load_correction,
)
from collectors.control.coverage import Coverage, CoveredStructured
from collectors.control.features import FEEDBACK_FEATURES, feedback_features
from collectors.plants.carracing import CARRACING_MODEL
from learners.offline import HORIZONS, drive_predictors
from learners.run_learner import feedback_warnings
from lfbl_data import read_log
from tests.helpers import run_cli

BOX = Coverage(
    low=np.array([1.0, -0.2, np.nan]), high=np.array([3.0, 0.2, np.nan]), v_low=-np.ones(2), v_high=np.ones(2)
)
"""V in [1, 3], β in [−0.2, 0.2], a third column unbounded (NaN: the log had no such signal)."""


def test_coverage_clamps_only_the_heading_free_columns_and_keeps_missing_signals_missing():
    x = np.array([[10.0, -5.0, 7.0, 9.0, 0.5, 4.0], [0.0, 0.0, 0.1, 2.0, 0.0, np.nan]])
    clamped = BOX.state(x)
    assert_allclose(clamped[0], [10.0, -5.0, 7.0, 3.0, 0.2, 4.0])  # position and heading untouched
    assert_allclose(clamped[1, :5], x[1, :5]) and np.isnan(clamped[1, 5])
    assert_allclose(BOX.virtual(np.array([[2.0, -0.5]])), [[1.0, -0.5]])


def test_a_covered_correction_is_the_correction_inside_its_box_and_its_edge_value_beyond():
    """Δβ = (w·V, 0): inside V ∈ [1, 3] it is w·V, beyond it w·3 (closed form)."""
    linear = LinearStructuredCorrection(("V",), np.array([[2.0], [0.0]]), np.zeros((2, 2, 1)))
    covered = CoveredStructured(linear, BOX)
    x = np.zeros((3, 5))
    x[:, 3] = [2.0, 5.0, 0.5]
    assert_allclose(covered(x)[0][:, 0], [4.0, 6.0, 2.0])
    assert_allclose(linear(x)[0][:, 0], [4.0, 10.0, 1.0])


def test_coverage_round_trips_through_correction_json_and_is_applied_only_when_asked(tmp_path):
    spec = {
        "kind": "structured-linear",
        "features": ["V"],
        "offset": [[2.0], [0.0]],
        "gain": [[[0.0], [0.0]], [[0.0], [0.0]]],
        "coverage": BOX.to_json(),
    }
    path = tmp_path / "correction.json"
    path.write_text(json.dumps(spec))
    x = np.zeros((1, 5))
    x[0, 3] = 5.0
    assert load_correction(path)(x)[0][0, 0] == 10.0  # extrapolates by default
    assert load_correction(path, covered=True)(x)[0][0, 0] == 6.0
    controller = learned_controller(
        CARRACING_MODEL, ControllerConfig(), path, plant="carracing", covered=True
    )
    assert isinstance(controller.correction, CoveredStructured)
    assert_allclose(controller.correction.coverage.high[:2], [3.0, 0.2])
    for bad in ({"state": [[1.0]], "v": [[0, 1], [0, 1]]}, {"state": [[3.0, 1.0]], "v": [[0, 1], [0, 1]]}):
        path.write_text(json.dumps({**spec, "coverage": bad}))
        with pytest.raises(CorrectionFileError, match=r"coverage\.state"):
            load_correction(path, covered=True)


def test_every_learner_records_the_box_of_its_training_steps(tmp_path, fixture_log):
    result = run_cli("learners.cli", "lstsq", "--log", str(fixture_log), "--out", str(tmp_path / "ls"))
    assert result.returncode == 0, result.stderr
    coverage = json.loads((tmp_path / "ls" / "correction.json").read_text())["coverage"]
    speeds = read_log(fixture_log).steps["x.V"]
    low, high = coverage["state"][0]
    assert speeds.min() <= low < high <= speeds.max()
    assert 0.99 < ((speeds >= low) & (speeds <= high)).mean() < 1.0  # quantiles, not min and max
    assert len(coverage["v"]) == 2


def test_a_correction_on_the_actuators_own_state_is_named_in_a_warning():
    names = ("V", "wheel_angle_lag", "prev_gas")
    linear = LinearStructuredCorrection(names, np.zeros((2, 3)), np.zeros((2, 2, 3)))
    assert feedback_features(WeightedStructured(CoveredStructured(linear, BOX), 0.5)) == [
        n for n in FEEDBACK_FEATURES if n in names
    ]
    warning = feedback_warnings(LinearizingController(CARRACING_MODEL, correction=linear))
    assert len(warning) == 1 and "prev_gas, wheel_angle_lag" in warning[0] and "feeds back" in warning[0]
    plain = LinearStructuredCorrection(("V",), np.zeros((2, 1)), np.zeros((2, 2, 1)))
    assert feedback_warnings(LinearizingController(CARRACING_MODEL, correction=plain)) == []


def test_drive_predictors_score_the_nominal_as_its_logged_loss_and_every_horizon(fixture_log):
    log = read_log(fixture_log)
    model = CARRACING_MODEL.__class__(**log.run.model)
    scores = drive_predictors(
        LinearizingController(model, ControllerConfig()), log.steps, log.episodes, log.dt
    )
    assert {f"open_loop_{k}" for k in HORIZONS} <= scores.keys()
    assert scores["open_loop_5"] < scores["open_loop_25"] < scores["open_loop_50"]
    assert scores["tail_loss"] > scores["one_step_loss"] > 0
