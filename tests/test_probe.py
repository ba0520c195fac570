"""``lfbl-learn probe``: what a log's signals can explain, on synthetic drives shaped like a real car's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from collectors.recorded.import_log import import_recording
from collectors.recorded.mapping import ImportMap
from collectors.recorded.synthetic import SyntheticDrive, drive, measurements, write_csv
from learners.cli import main as learn_main
from learners.probe import ProbeConfig, probe
from lfbl_data import read_log
from lfbl_data.config import load_config
from tests.helpers import ROOT

CSV_MAP = ROOT / "examples" / "import" / "racecar_csv.toml"
DRIVE = SyntheticDrive(seconds=90.0, stop=(40.0, 42.0), gap=(60.0, 60.5), seed=7)


def _drive_log(tmp_path: Path, lag: int) -> Path:
    """The synthetic drive imported, its acceleration logged ``lag`` steps before the car gets it."""
    states = drive(DRIVE)
    recorded = measurements(DRIVE, states)
    applied = states["u"][:, 0]
    logged = np.r_[applied[lag:], np.repeat(applied[-1], lag)]
    recorded["commands"]["accel"] = np.repeat(logged, 2)
    write_csv(tmp_path / "drive.csv", recorded)
    mapping = load_config(ImportMap, CSV_MAP, [])
    import_recording("csv", tmp_path / "drive.csv", mapping, tmp_path / "drive.mcap", overwrite=True)
    return tmp_path / "drive.mcap"


def test_history_explains_a_lag_the_state_does_not(tmp_path):
    """Logged two steps early, the acceleration's effect is in no input of the step (the previous
    input is still one step short); two steps of history explain it, and every fit stays above the
    floor and below the nominal."""
    result = probe(read_log(_drive_log(tmp_path, lag=2)), ProbeConfig(history=(0, 2)))
    now, remembered = (result["history"][h]["vs_nominal"] for h in ("0", "2"))
    assert remembered < 0.5 * now
    assert result["floor"] < remembered < now < 1.0
    assert result["next_step"]["vs_nominal"] >= result["floor"]


def test_without_a_lag_history_adds_little(tmp_path):
    result = probe(read_log(_drive_log(tmp_path, lag=0)), ProbeConfig(history=(0, 3)))
    now, remembered = (result["history"][h]["vs_nominal"] for h in ("0", "3"))
    assert now < 0.5  # the mismatch is in the span of z, u and z·u
    assert remembered > 0.6 * now


def test_the_probe_command_prints_and_writes_nothing(tmp_path, capsys):
    log = _drive_log(tmp_path, lag=0)
    before = sorted(tmp_path.iterdir())
    assert learn_main(["probe", "--log", str(log), "--json", "--set", "history=[0,1]"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["history"]) == {"0", "1"} and 0 < result["history"]["1"]["vs_nominal"] < 1
    assert learn_main(["probe", "--log", str(log)]) == 0
    out = capsys.readouterr().out
    assert "floor: no virtual input goes below" in out and "previous 8 steps'" in out
    assert sorted(tmp_path.iterdir()) == before


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("history=[-1]", "history"),
        ("history=[0,0]", "history"),
        ("history=[51]", "history"),
        ("ridges=[-1]", "ridges"),
    ],
)
def test_bad_probe_settings_are_one_line(tmp_path, capsys, setting, message):
    log = _drive_log(tmp_path, lag=0)
    assert learn_main(["probe", "--log", str(log), "--set", setting]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_repeated_regressor_without_ridge_still_fits():
    """Two inputs one function of the other (a real log's steering angle and kinematic slip angle)
    leave the unridged normal equations singular; the fit still explains the error."""
    from learners.probe import _fit_loss, _Steps

    rng = np.random.default_rng(0)
    n = 400
    z = rng.normal(size=(n, 1))
    error = np.column_stack([2.0 * z[:, 0], -z[:, 0]])
    zero = np.zeros((n, 2))
    data = _Steps(
        np.zeros(n), zero, error, zero, np.column_stack([np.ones(n), zero[:, 0]]), zero, np.ones(n, bool)
    )
    b_bar = np.array([[0.5 * 0.04**2, 0], [0.04, 0], [0, 0.5 * 0.04**2], [0, 0.04]])
    data.h = error @ b_bar.T  # what the step did: the error itself
    train = np.arange(n) < 300
    loss = _fit_loss(data, np.column_stack([z, z]), train, ~train, 0.0, 0.04)
    assert np.all(np.isfinite(loss)) and loss.max() < 1e-12
