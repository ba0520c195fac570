"""The direct LFBL learner: its correction against closed forms, the export against the offline scorer,
exact resume, conditioning by construction, and the E1 mismatch learned to the oracle's precision."""

from __future__ import annotations

import csv
import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from collectors.control.controller import decoupling_matrix, drift, nominal_terms
from collectors.control.corrections import CorrectionFileError, learned_controller, load_correction
from learners.direct import DirectTrainer
from learners.direct_model import DEFAULT_INPUTS, DirectConfig, feature_names, resolved, step_losses, tensors
from learners.evaluate import controller_of, model_of
from learners.offline import offline_losses
from learners.run_learner import run_direct
from lfbl_data import read_log
from lfbl_data.config import load_config
from lfbl_data.schema import columns

QUICK = DirectConfig(max_epochs=3, hidden_units=(16,))


@pytest.fixture(scope="module")
def explored_log(tmp_path_factory) -> Path:
    """E1's mismatch (model l_r 0.5, plant 1.0) with wide exploration: 40 episodes, 10,000 steps."""
    config = load_config(
        BicycleCollectConfig, overrides=["episodes=40", "seed=3", "exploration.input_noise=[0.3, 0.6]"]
    )
    path = tmp_path_factory.mktemp("logs") / "explored.mcap"
    return Path(collect_bicycle(config, path, progress=False)["path"])


def test_zero_output_is_the_nominal_model(fixture_log, tmp_path):
    """Before training the correction is exactly zero and implies the nominal model's v = b + A u."""
    log = read_log(fixture_log)
    trainer = DirectTrainer(QUICK, log, tmp_path / "run")
    data = trainer.train
    x = log.steps.select(columns("x")).to_numpy()
    u = log.steps.select(columns("u")).to_numpy()
    model = model_of(log)
    with torch.no_grad():
        terms = trainer.module(data.phi).numpy()
    assert np.abs(terms).max() <= 1e-12  # rounding only: α_p − α_m is computed, not assumed
    rows = np.flatnonzero(~log.steps["speed_guard"].to_numpy())[:50]
    from collectors.control.features import features

    phi = torch.as_tensor(features(feature_names(trainer.config), x[rows]), dtype=torch.float64)
    with torch.no_grad():
        implied = trainer.module.implied_v(phi, torch.as_tensor(u[rows])).numpy()
    expected = drift(x[rows], model) + np.einsum("nij,nj->ni", decoupling_matrix(x[rows], model), u[rows])
    assert_allclose(implied, expected, rtol=1e-12, atol=1e-12)


def test_the_exported_correction_is_the_inverse_the_scorer_sees(fixture_log, tmp_path):
    """The torch.export and ONNX files hold the trained law: the offline scorer's implied v and loss for the
    loaded correction equal the learner's own, on every held-out step."""
    run_direct(dataclasses.replace(QUICK, target="discrete"), fixture_log, tmp_path / "run", quiet=True)
    log = read_log(fixture_log)
    trainer_config = resolved(dataclasses.replace(QUICK, target="discrete"), log)
    trainer = DirectTrainer(trainer_config, log, tmp_path / "again")
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    trainer.best, trainer.polished = saved["best"], saved["polished"]
    trainer.module.load_state_dict(trainer.exported_state()[0])
    heldout = trainer.heldout_steps.filter(~trainer.heldout_steps["speed_guard"])
    data = tensors(heldout, log.episodes, log.dt, feature_names(trainer.config), "discrete")
    with torch.no_grad():
        own = step_losses(trainer.module, data, trainer.target_map).numpy()
    for name in ("correction.json", "correction-onnx.json"):
        controller = learned_controller(
            model_of(log), controller_of(log), tmp_path / "run" / name, plant="bicycle"
        )
        loss, _ = offline_losses(controller, heldout, log.episodes, log.dt)
        finite = np.isfinite(loss)
        assert_allclose(loss[finite], own, rtol=1e-4)
    assert load_correction(tmp_path / "run").names == feature_names(trainer.config)


def test_alpha_stays_well_conditioned_whatever_the_network_outputs(fixture_log, tmp_path):
    """det α_p / det α_m = 1 / det G stays within the bounds the heads allow, even at saturation."""
    log = read_log(fixture_log)
    trainer = DirectTrainer(QUICK, log, tmp_path / "run")
    with torch.no_grad():
        head = trainer.module.linear
        head.bias.copy_(torch.tensor([0.0, 0.0, 50.0, 50.0, 50.0, 50.0]))
        low = trainer.module.min_det(trainer.train.phi)
        head.bias.copy_(torch.tensor([0.0, 0.0, -50.0, -50.0, 50.0, -50.0]))
        _, _, (g11, g12, g21, g22), *_ = trainer.module.terms(trainer.train.phi)
    c = QUICK
    assert low >= np.exp(-2 * c.gain_range) / (1 + c.coupling_max**2) * (1 - 1e-9)
    det = (g11 * g22 - g12 * g21).numpy()
    assert det.min() >= np.exp(-2 * c.gain_range) * (1 - c.coupling_max**2) * (1 - 1e-9)


def test_a_resumed_run_takes_the_same_steps(fixture_log, tmp_path):
    config = dataclasses.replace(QUICK, max_epochs=4)
    log = read_log(fixture_log)
    DirectTrainer(config, log, tmp_path / "straight").run(progress=False)
    DirectTrainer(dataclasses.replace(config, max_epochs=2), log, tmp_path / "resumed").run(progress=False)
    DirectTrainer(config, log, tmp_path / "resumed").run(resume=True, progress=False)

    def rows(folder: str) -> list[dict]:
        """The epochs' rows (each run's L-BFGS polish has its own row, lr = nan)."""
        with open(tmp_path / folder / "metrics.csv") as f:
            rows = [{k: v for k, v in r.items() if k != "wall_seconds"} for r in csv.DictReader(f)]
        return [r for r in rows if r["lr"] != "nan"]

    assert rows("straight") == rows("resumed")
    straight = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=False)["module"]
    resumed = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=False)["module"]
    assert all(torch.equal(straight[k], resumed[k]) for k in straight)


def test_a_checkpoint_from_another_run_is_refused_on_resume(fixture_log, tmp_path):
    """A checkpoint copied in from a run on another log, or with other settings, was resumed, exit 0
    (issue #40, item 5): each checkpoint records its log's SHA-256 and its settings."""
    import shutil

    from learners.run_learner import run_direct
    from learners.sac import CheckpointError
    from tests.helpers import FIXTURES

    quick = dataclasses.replace(QUICK, max_epochs=2)
    other_log = FIXTURES / "bicycle_small_format2.mcap"  # other bytes: another SHA-256
    runs = {
        "a": (fixture_log, quick),
        "b": (other_log, quick),
        "c": (fixture_log, dataclasses.replace(quick, lr=5e-3)),
    }
    for name, (path, config) in runs.items():
        run_direct(config, path, tmp_path / name, quiet=True)
    log = read_log(fixture_log)
    for other, says in (("b", "another log"), ("c", "other settings (lr)")):
        shutil.copy(tmp_path / other / "checkpoint.pt", tmp_path / "a" / "checkpoint.pt")
        with pytest.raises(CheckpointError, match=rf"was trained on {re.escape(says)}"):
            DirectTrainer(QUICK, log, tmp_path / "a").run(resume=True, progress=False)


def test_default_inputs_add_the_measured_signals_only_where_a_log_has_them(fixture_log):
    assert resolved(DirectConfig(), read_log(fixture_log)).inputs == DEFAULT_INPUTS


def test_a_correction_on_measured_signals_is_refused_where_the_plant_has_none(fixture_log, tmp_path):
    run_direct(
        dataclasses.replace(QUICK, inputs=("V", "yaw_rate")),
        FIXTURE_IMPORT(tmp_path),
        tmp_path / "r",
        quiet=True,
    )
    log = read_log(fixture_log)
    with pytest.raises(CorrectionFileError, match="only a recorded car's log has"):
        learned_controller(model_of(log), controller_of(log), tmp_path / "r", plant=log.plant_kind)


def FIXTURE_IMPORT(tmp_path: Path) -> Path:
    """A synthetic drive imported from its CSV (the recorded tests' own drive, 60 s)."""
    from collectors.recorded.import_log import import_recording
    from collectors.recorded.mapping import ImportMap
    from collectors.recorded.synthetic import SyntheticDrive, drive, measurements, write_csv
    from tests.helpers import ROOT

    config = SyntheticDrive(seconds=60.0, stop=(30.0, 32.0), gap=(40.0, 40.5))
    write_csv(tmp_path / "drive.csv", measurements(config, drive(config)))
    mapping = load_config(ImportMap, ROOT / "examples" / "import" / "racecar_csv.toml")
    import_recording("csv", tmp_path / "drive.csv", mapping, tmp_path / "drive.mcap")
    return tmp_path / "drive.mcap"


@pytest.mark.slow
def test_direct_learns_the_e1_mismatch_to_the_oracles_precision(tmp_path, explored_log):
    """Without lstsq's features: the E1 open-loop gap closed to 99 % and the held-out gap to 99.9 %."""
    evaluation = run_direct(DirectConfig(max_epochs=150), explored_log, tmp_path / "run", quiet=True)
    assert evaluation["gap_closed_e1_return"] >= 0.99
    assert evaluation["gap_closed_heldout_loss"] >= 0.999
    assert evaluation["warnings"] == []


def test_nominal_terms_of_the_export_match_the_controllers(fixture_log, tmp_path):
    """The exported module's nominal α_m is the controller's, guarded speed included: a zero
    correction adds exactly nothing at a state below the speed floor."""
    log = read_log(fixture_log)
    trainer = DirectTrainer(QUICK, log, tmp_path / "run")
    x = np.array([[0.0, 0.0, 0.3, 0.05, 0.1], [1.0, 2.0, -2.0, -0.02, -0.3], [0.0, 0.0, 1.0, 3.0, 0.2]])
    from collectors.control.features import features

    phi = torch.as_tensor(features(feature_names(trainer.config), x), dtype=torch.float64)
    with torch.no_grad():
        assert np.abs(trainer.module(phi).numpy()).max() <= 1e-12
    _, _, guard = nominal_terms(x, model_of(log), controller_of(log).speed_floor)
    assert guard.tolist() == [True, True, False]


def test_a_polish_that_puts_the_law_onto_its_gain_bound_is_left_out(fixture_log, tmp_path):
    """The module's share of steps at its gain bound (the law's α against α_m, row by row): 0 at the
    nominal model, every step once the slip rate's gain is pinned at the bound. A polish that puts a
    law off its bound onto it is left out of the export; one from a best epoch already there stays."""
    from learners.offline import AT_BOUND

    log = read_log(fixture_log)
    trainer = DirectTrainer(QUICK, log, tmp_path / "run")
    module, phi = trainer.module, trainer.sample.phi
    with torch.no_grad():
        assert module.at_bound(phi, AT_BOUND) == 0.0
        last = module.linear if module.linear is not None else module.mlp[-1]
        # the model's slip-rate gain pinned at e^-gain_range: its inverse, the law, at e^gain_range
        last.bias[3] = -50.0
        assert module.at_bound(phi, AT_BOUND) == 1.0
    best = trainer.best["state"]
    half = trainer.best["loss"] / 2
    trainer.polished = {"loss": half, "state": best, "at_bound": 1.0, "epoch_at_bound": 0.0}
    assert trainer.polish_onto_bound() and trainer.exported_state() == (best, trainer.best["loss"])
    trainer.polished["epoch_at_bound"] = 0.9  # the best epoch was on its bound already: the polish stays
    assert not trainer.polish_onto_bound() and trainer.exported_state()[1] == half
