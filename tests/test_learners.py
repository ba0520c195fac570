"""Learners: dataset conversion, least squares against the exact correction, SAC (tiny) runs,
NaN stops, resume equality."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from collectors.control.controller import ControllerConfig, LinearizingController
from collectors.control.corrections import learned_controller, load_correction
from collectors.control.features import STRUCTURED_FEATURES
from learners.evaluate import compare, model_of, one_step_loss, plant_of, split_episodes
from learners.lstsq import LstsqConfig, fit_lstsq
from learners.problem import LFBLEnv, ProblemConfig, residual_transitions, to_mdp_dataset
from learners.sac import Trainer, TrainingDiverged
from learners.sac_config import SACConfig
from lfbl_data import read_log
from lfbl_data.config import load_config
from lfbl_data.errors import LfblError


@pytest.fixture(scope="module")
def explored_log(tmp_path_factory) -> Path:
    """E1's mismatch with wide exploration on the applied input: 40 episodes, 10,000 steps."""
    config = load_config(
        BicycleCollectConfig, overrides=["episodes=40", "seed=3", "exploration.input_noise=[0.3, 0.6]"]
    )
    return Path(
        collect_bicycle(config, tmp_path_factory.mktemp("logs") / "explored.mcap", progress=False)["path"]
    )


def test_dataset_conversion_keeps_every_transition_and_flag(fixture_log):
    log = read_log(fixture_log)
    arrays = residual_transitions(log.steps, log.episodes, model_of(log), log.dt, ProblemConfig())
    assert len(arrays["observations"]) == log.steps.height == 600
    assert arrays["timeouts"].sum() == 6 and arrays["terminals"].sum() == 0
    assert np.flatnonzero(arrays["timeouts"]).tolist() == [99, 199, 299, 399, 499, 599]
    dataset = to_mdp_dataset(arrays)
    assert dataset.transition_count == 600
    assert [e.transition_count for e in dataset.episodes] == [100] * 6
    # The logged exploration is the logged action: u − u_m(x, v), here the input noise (σ = 0.05).
    assert 0.02 < arrays["actions"][:, 0].std() < 0.08


def test_dataset_refuses_non_finite_values(fixture_log):
    log = read_log(fixture_log)
    arrays = residual_transitions(log.steps, log.episodes, model_of(log), log.dt, ProblemConfig())
    arrays["rewards"][17] = np.nan
    with pytest.raises(LfblError, match="rewards holds a non-finite value at row 17"):
        to_mdp_dataset(arrays)


def test_lstsq_recovers_the_exact_l_r_correction(explored_log):
    log = read_log(explored_log)
    correction, _ = fit_lstsq(
        log.steps, log.episodes, model_of(log), log.dt, LstsqConfig(target="continuous")
    )
    expected_offset = np.zeros((2, len(STRUCTURED_FEATURES)))
    expected_offset[1, STRUCTURED_FEATURES.index("V_sin_beta")] = 1 / 0.5 - 1 / 1.0
    assert_allclose(correction.offset, expected_offset, atol=2e-3)
    assert_allclose(correction.gain, 0.0, atol=2e-3)


def test_lstsq_discrete_target_beats_the_continuous_oracle(explored_log):
    log = read_log(explored_log)
    train, heldout = split_episodes(log, 0.25, seed=0)
    correction, _ = fit_lstsq(train, log.episodes, model_of(log), log.dt, LstsqConfig(target="discrete"))
    learned = LinearizingController(model_of(log), ControllerConfig(), correction=correction)
    oracle = LinearizingController(plant_of(log), ControllerConfig())
    plant = plant_of(log)
    assert (
        one_step_loss(learned, plant, heldout, log.dt).mean()
        < 0.8 * one_step_loss(oracle, plant, heldout, log.dt).mean()
    )


def test_lstsq_file_drives_the_collector(tmp_path, explored_log):
    log = read_log(explored_log)
    correction, _ = fit_lstsq(log.steps, log.episodes, model_of(log), log.dt, LstsqConfig())
    path = tmp_path / "correction.json"
    path.write_text(json.dumps(correction.to_json()))
    loaded = load_correction(path)
    x = log.steps.select("x.p_x", "x.p_y", "x.psi", "x.V", "x.beta").to_numpy()[:50]
    for a, b in zip(loaded(x), correction(x), strict=True):
        assert_allclose(a, b)
    comparison = compare(
        learned_controller(model_of(log), ControllerConfig(), path, plant="bicycle"), log, log.steps[:2000]
    )
    assert comparison.gap_closed("e1_return") > 0.99


def metrics(out: Path) -> list[dict]:
    with open(out / "metrics.csv") as f:
        return list(csv.DictReader(f))


def tiny(mode: str, **extra) -> SACConfig:
    overrides = [f'mode="{mode}"', "hidden_units=[32, 32]", "batch_size=128", "eval_states=1000"]
    overrides += [f"{k}={v}" for k, v in extra.items()]
    return load_config(SACConfig, overrides=overrides)


@pytest.mark.slow
def test_tiny_offline_sac_lowers_the_heldout_loss(tmp_path, explored_log):
    log = read_log(explored_log)
    result = Trainer(tiny("offline", steps=2500, eval_every=500), log, tmp_path / "sac").run(progress=False)
    rows = metrics(tmp_path / "sac")
    assert float(rows[-1]["heldout_loss"]) < 0.5 * float(rows[0]["heldout_loss"])
    assert np.isfinite(result["heldout_loss"])
    assert (tmp_path / "sac" / "policy.pt2").is_file() and (tmp_path / "sac" / "correction.json").is_file()


@pytest.mark.slow
def test_tiny_online_sac_lowers_the_heldout_loss(tmp_path, explored_log):
    log = read_log(explored_log)
    # Online starts from an empty buffer: it first gets worse, then passes its start by ~4,000 steps.
    Trainer(tiny("online", steps=5000, random_steps=500, eval_every=500), log, tmp_path / "on").run(
        progress=False
    )
    rows = metrics(tmp_path / "on")
    assert float(rows[-1]["heldout_loss"]) < 0.5 * float(rows[0]["heldout_loss"])


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped:UserWarning")  # the wrapper is the env
def test_online_env_passes_check_env():
    from gymnasium.utils.env_checker import check_env

    from collectors.plants.bicycle import BicycleParams

    for framing in ("residual", "structured"):
        env = LFBLEnv(BicycleParams(l_r=1.0), BicycleParams(l_r=0.5), ProblemConfig(framing=framing))
        check_env(env, skip_render_check=True)


def test_nan_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path, explored_log, monkeypatch):
    log = read_log(explored_log)
    trainer = Trainer(tiny("offline", steps=60, checkpoint_every=20, eval_every=20), log, tmp_path / "nan")
    update = trainer.algo.update

    def poisoned(batch):
        out = update(batch)
        if trainer.step >= 44:
            out["critic_loss"] = float("nan")
        return out

    monkeypatch.setattr(trainer.algo, "update", poisoned)
    with pytest.raises(TrainingDiverged, match="critic_loss became nan at step 45"):
        trainer.run(progress=False)
    state = (tmp_path / "nan" / "checkpoints" / "latest" / "state.json").read_text()
    assert '"step": 40' in state


def test_nan_weight_is_caught_before_it_is_checkpointed(tmp_path, explored_log):
    log = read_log(explored_log)
    trainer = Trainer(tiny("offline", steps=20, checkpoint_every=10, eval_every=100), log, tmp_path / "w")
    trainer.run(progress=False)
    with torch.no_grad():
        next(trainer.algo.impl.modules.policy.parameters()).fill_(float("nan"))
    with pytest.raises(TrainingDiverged, match="weight is NaN"):
        trainer._save()


@pytest.mark.parametrize("mode", ["offline", "online"])
def test_resumed_run_takes_the_same_updates(tmp_path, explored_log, mode):
    log = read_log(explored_log)
    extra = {"checkpoint_every": 15, "eval_every": 15} | ({"random_steps": 10} if mode == "online" else {})
    whole = Trainer(tiny(mode, steps=45, **extra), log, tmp_path / "whole")
    whole.run(progress=False)
    Trainer(tiny(mode, steps=30, **extra), log, tmp_path / "cut").run(progress=False)
    resumed = Trainer(tiny(mode, steps=45, **extra), log, tmp_path / "cut")
    resumed.run(resume=True, progress=False)
    for a, b in zip(metrics(tmp_path / "whole"), metrics(tmp_path / "cut"), strict=True):
        assert {k: v for k, v in a.items() if k != "wall_seconds"} == {
            k: v for k, v in b.items() if k != "wall_seconds"
        }
    for p, q in zip(
        whole.algo.impl.modules.policy.parameters(),
        resumed.algo.impl.modules.policy.parameters(),
        strict=True,
    ):
        assert torch.equal(p, q)


def test_paper_preset_runs_online_with_its_tracking_reward(tmp_path, explored_log):
    from learners.sac_config import PRESETS

    config = load_config(SACConfig, [PRESETS["paper"]], ["steps=40", "random_steps=20", "eval_every=20"])
    assert (config.gamma, config.batch_size, config.temp_learning_rate) == (0.99, 100, 0.0)
    assert (config.problem.framing, config.problem.reward) == ("structured", "tracking")
    Trainer(config, read_log(explored_log), tmp_path / "paper").run(progress=False)
    correction = load_correction(tmp_path / "paper")
    dbeta, dalpha = correction(np.tile([0, 0, 0, 1.0, 0], (3, 1)))
    assert dbeta.shape == (3, 2) and dalpha.shape == (3, 2, 2)


def test_a_used_folder_is_replaced_only_with_overwrite_and_then_entirely(tmp_path):
    """A finished run is not overwritten silently; --overwrite deletes every file of the old run
    (here SAC's policy and checkpoints under an lstsq run), so one folder never holds two learners."""
    from tests.helpers import FIXTURES
    from tests.test_bad_inputs import invoke

    log, out = str(FIXTURES / "bicycle_small.mcap"), tmp_path / "run"
    code, _, err = invoke("lfbl-learn", ["sac", "--log", log, "--out", str(out), "--steps", "20", "--quiet"])
    assert code == 0, err
    assert (out / "policy.pt2").is_file() and (out / "checkpoints").is_dir()
    argv = ["lstsq", "--log", log, "--out", str(out)]
    code, _, err = invoke("lfbl-learn", argv)
    assert code == 2 and "already holds a finished lfbl-learn sac run" in err and "--overwrite" in err, err
    assert (out / "policy.pt2").is_file()  # nothing touched
    code, _, err = invoke("lfbl-learn", [*argv, "--overwrite"])
    assert code == 0, err
    names = {p.name for p in out.iterdir()} - {".lfbl-learn.lock"}
    assert names == {"config.toml", "correction.json", "evaluation.json", "inputs.json", "metrics.csv"}
    assert len((out / "metrics.csv").read_text().splitlines()) == 2  # header + this run
    assert json.loads((out / "inputs.json").read_text())["learner"] == "lstsq"


def test_a_folder_of_other_files_is_never_a_learners_output(tmp_path):
    from tests.helpers import FIXTURES
    from tests.test_bad_inputs import invoke

    (tmp_path / "notes.txt").write_text("mine")
    argv = ["lstsq", "--log", str(FIXTURES / "bicycle_small.mcap"), "--out", str(tmp_path), "--overwrite"]
    code, _, err = invoke("lfbl-learn", argv)
    assert code == 2 and "holds files no lfbl-learn command wrote (notes.txt)" in err, err
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_a_heldout_gap_within_the_noise_is_marked_not_significant():
    from learners.evaluate import gap_significant

    rng = np.random.default_rng(0)
    episode = np.repeat(np.arange(10), 100)
    noise = rng.normal(0.0, 1.0, 1000) + np.repeat(rng.normal(0.0, 1.0, 10), 100)  # episodes differ too
    assert not gap_significant(noise, episode)
    assert gap_significant(noise + 3.0, episode)


@pytest.mark.parametrize("select", ["best", "last"])
def test_the_exported_policy_is_the_best_on_validation_or_the_last(tmp_path, fixture_log, select):
    config = load_config(
        SACConfig, overrides=["steps=60", "eval_every=10", "batch_size=16", f'select="{select}"']
    )
    result = Trainer(config, read_log(fixture_log), tmp_path / "run").run(progress=False)
    with open(tmp_path / "run" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    if select == "last":
        assert result["selected_step"] == 60 and "validation_loss" not in rows[0]
        return
    best = min(rows, key=lambda r: float(r["validation_loss"]))
    assert result["selected_step"] == int(best["step"])
    # The exported policy is that step's: its held-out loss is the one logged at that step.
    assert result["heldout_loss"] == pytest.approx(float(best["heldout_loss"]), rel=1e-6)


def test_sac_exports_the_nominal_model_where_no_policy_beats_it_on_validation(tmp_path, fixture_log):
    """20 steps are not enough to beat the nominal model on the fixture log: the export is the zero
    correction, said in a warning; "best-step" exports the best policy anyway."""
    from learners.run_learner import run_sac

    evaluation = run_sac(tiny("offline", steps=20, eval_every=10), fixture_log, tmp_path / "s", quiet=True)
    assert evaluation["training"]["exported"] == "nominal"
    assert evaluation["training"]["best_validation_vs_nominal"] >= 1.0
    assert json.loads((tmp_path / "s" / "correction.json").read_text())["kind"] == "structured-linear"
    assert evaluation["heldout_loss"]["learned"] == evaluation["heldout_loss"]["nominal"]
    assert any("no SAC policy beat the nominal model" in w for w in evaluation["warnings"])
    config = tiny("offline", steps=20, eval_every=10, select='"best-step"')
    kept = run_sac(config, fixture_log, tmp_path / "b", quiet=True)
    assert "exported" not in kept["training"]
    assert json.loads((tmp_path / "b" / "correction.json").read_text())["kind"] == "residual-policy"


def test_an_ensemble_is_the_mean_of_its_members_and_refuses_mixed_kinds(tmp_path, fixture_log):
    from collectors.control.corrections import CorrectionFileError, EnsembleStructured
    from learners.run_learner import run_ensemble, run_lstsq

    for name, ridge in (("a", 0.0), ("b", 1e-3)):
        run_lstsq(LstsqConfig(ridge=ridge), fixture_log, tmp_path / name, quiet=True)
    evaluation = run_ensemble([tmp_path / "a", tmp_path / "b"], fixture_log, tmp_path / "ens")
    ensemble = load_correction(tmp_path / "ens")
    assert isinstance(ensemble, EnsembleStructured)
    a, b = load_correction(tmp_path / "a"), load_correction(tmp_path / "b")
    x = np.random.default_rng(0).uniform([-1, -1, -3, 0.5, -0.3], [1, 1, 3, 3, 0.3], (50, 5))
    for got, one, other in zip(ensemble(x), a(x), b(x), strict=True):
        assert_allclose(got, 0.5 * (one + other), atol=1e-12)
    assert evaluation["gap_closed_e1_return"] > 0.99 and evaluation["members"] == [
        "../a/correction.json",
        "../b/correction.json",
    ]
    policy = tiny("offline", steps=20, select='"best-step"')  # a policy even where it loses to the nominal
    Trainer(policy, read_log(fixture_log), tmp_path / "sac").run(progress=False)
    with pytest.raises(CorrectionFileError, match="mix structured corrections"):
        run_ensemble([tmp_path / "a", tmp_path / "sac"], fixture_log, tmp_path / "mixed")
    with pytest.raises(CorrectionFileError, match="is itself an ensemble"):
        run_ensemble([tmp_path / "a", tmp_path / "ens"], fixture_log, tmp_path / "nested")
    assert (
        not (tmp_path / "mixed").exists() and not (tmp_path / "nested").exists()
    )  # refused: nothing written
