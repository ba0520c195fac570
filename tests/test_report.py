"""lfbl-report on run folders: figures, metrics.json against the replay logs, partial runs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from analysis.report import build_report
from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from learners.evaluate import model_of, split_episodes
from learners.learner_folder import RunDir
from learners.lstsq import LstsqConfig, fit_lstsq
from learners.sac import Trainer
from learners.sac_config import SACConfig
from lfbl_data import read_log
from lfbl_data.config import load_config
from lfbl_data.tracking import episode_tracking
from tests.helpers import run_cli

pytestmark = pytest.mark.slow  # make test-fast skips this module


def collect(path: Path, episodes: int = 20) -> Path:
    config = load_config(
        BicycleCollectConfig, overrides=[f"episodes={episodes}", "exploration.input_noise=[0.3, 0.6]"]
    )
    return Path(collect_bicycle(config, path, progress=False)["path"])


@pytest.fixture(scope="module")
def full_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("run")
    log = read_log(collect(run / "logs" / "train.mcap"))
    train, _ = split_episodes(log, 0.2, 0)
    correction, _ = fit_lstsq(train, log.episodes, model_of(log), log.dt, LstsqConfig())
    lstsq = RunDir(run / "learn" / "lstsq")
    lstsq.write_config(LstsqConfig())
    lstsq.write_json("correction.json", correction.to_json())
    for seed in (0, 1):
        config = load_config(
            SACConfig, overrides=[f"seed={seed}", "steps=150", "eval_every=50", "hidden_units=[16, 16]"]
        )
        Trainer(config, log, run / "learn" / f"sac-{seed}").run(progress=False)
    build_report(run)
    return run


def test_every_figure_is_written_and_not_empty(full_run):
    report = full_run / "report"
    for name in ("paths_planner", "paths_tracked", "step_loss", "learning_curves", "seed_spread"):
        path = report / f"{name}.png"
        assert path.is_file() and path.stat().st_size > 10_000, name
        assert f"({name}.png)" in (report / "report.md").read_text()


def test_metrics_equal_a_direct_computation_from_the_replay_logs(full_run):
    metrics = json.loads((full_run / "report" / "metrics.json").read_text())
    assert set(metrics["controllers"]) == {"nominal", "oracle", "lstsq", "sac-0", "sac-1"}
    for name, result in metrics["controllers"].items():
        for policy in ("planner", "tracked"):
            log = read_log(full_run / "report" / "replays" / f"{name}-{policy}.mcap")
            assert log.run.extra["replayed_controller"] == name
            row = episode_tracking(log.steps, log.episodes).row(0, named=True)
            assert result[f"e1_{policy}"]["tracking_return"] == pytest.approx(
                row["tracking_return"], rel=1e-12
            )
            assert result[f"e1_{policy}"]["final_position_error"] == pytest.approx(
                row["final_position_error"]
            )
    nominal, oracle = metrics["controllers"]["nominal"], metrics["controllers"]["oracle"]
    lstsq = metrics["controllers"]["lstsq"]
    expected = (lstsq["e1_planner"]["tracking_return"] - nominal["e1_planner"]["tracking_return"]) / (
        oracle["e1_planner"]["tracking_return"] - nominal["e1_planner"]["tracking_return"]
    )
    assert lstsq["gap_closed"]["e1_planner_return"] == pytest.approx(expected)
    assert metrics["missing"] == []


def test_a_partial_run_reports_what_is_there_and_names_what_is_missing(tmp_path, full_run):
    run = tmp_path / "partial"
    (run / "logs").mkdir(parents=True)
    data = (full_run / "logs" / "train.mcap").read_bytes()
    (run / "logs" / "cut.mcap.part").write_bytes(data[: len(data) // 2])  # a killed collector's file
    (run / "learn" / "broken").mkdir(parents=True)
    report = build_report(run)
    metrics = json.loads((run / "report" / "metrics.json").read_text())
    assert any("no correction.json" in m for m in metrics["missing"])
    assert any("cut short" in w for w in metrics["warnings"])
    assert set(metrics["controllers"]) == {"nominal", "oracle"}
    text = report.read_text()
    assert "## Missing or damaged" in text and "learn/broken has no correction.json" in text


def test_an_empty_run_folder_says_what_is_missing(tmp_path):
    run = tmp_path / "empty"
    run.mkdir()
    build_report(run)
    metrics = json.loads((run / "report" / "metrics.json").read_text())
    assert any("no logs in logs/" in m for m in metrics["missing"])
    assert any("no learners in learn/" in m for m in metrics["missing"])


def test_cli_prints_where_the_report_is(tmp_path, full_run):
    run = tmp_path / "copy"
    shutil.copytree(full_run, run, ignore=shutil.ignore_patterns("report", "cache"))
    result = run_cli("analysis.cli", str(run), timeout=300)
    assert result.returncode == 0, result.stderr
    assert f"report: {run / 'report' / 'report.md'}" in result.stdout
    assert "lstsq" in result.stdout


def test_the_seed_spread_is_reported_per_task_from_each_seeds_gap(full_run):
    metrics = json.loads((full_run / "report" / "metrics.json").read_text())
    spread = metrics["seed_spread"]["E1"]["sac-offline"]
    gaps = [metrics["controllers"][f"sac-{s}"]["gap_closed"]["e1_planner_return"] for s in (0, 1)]
    assert sorted(spread["gap_closed"].values()) == pytest.approx(sorted(gaps))
    assert spread["mean"] == pytest.approx(np.mean(gaps))
    assert spread["std"] == pytest.approx(np.std(gaps, ddof=1))
    assert set(metrics["seed_spread"]) == {"E1"}  # lstsq has one seed: no spread; no --task given
    assert (full_run / "report" / "report.md").read_text().count("(seed_spread.png)") == 1


def test_a_learner_fitted_on_another_log_is_named(tmp_path, full_run):
    """A learner folder copied from another run is scored on this run's log, with a warning that
    its numbers are on another log's episodes; one fitted on this log gets none."""
    from learners.run_learner import log_inputs

    run = tmp_path / "other"
    collect(run / "logs" / "train.mcap", episodes=10)
    for name, log in (("copied", full_run / "logs" / "train.mcap"), ("own", run / "logs" / "train.mcap")):
        shutil.copytree(full_run / "learn" / "lstsq", run / "learn" / name)
        (run / "learn" / name / "inputs.json").write_text(json.dumps(log_inputs(log, "lstsq")))
    build_report(run)
    warnings = json.loads((run / "report" / "metrics.json").read_text())["warnings"]
    assert [w for w in warnings if "was fitted on" in w] == [
        f"learn/copied was fitted on {(full_run / 'logs' / 'train.mcap').resolve()}, not on logs/train.mcap: "
        "its held-out loss and returns here are on another log's episodes"
    ]


def test_a_task_the_log_does_not_cover_is_named(tmp_path):
    """A log recorded at 50–60 m/s holds no state E1 visits (1 m/s down to rest): the report says the
    learners would extrapolate on all of it."""
    run = tmp_path / "fast"
    config = load_config(BicycleCollectConfig, overrides=["episodes=6", "initial.V=[50, 60]"])
    collect_bicycle(config, run / "logs" / "train.mcap", progress=False)
    build_report(run)
    warnings = json.loads((run / "report" / "metrics.json").read_text())["warnings"]
    assert [w for w in warnings if w.startswith("E1: only")] == [
        "E1: only 0 % of its steps (the oracle's replay) lie where logs/train.mcap has states (V, β); the "
        "learners extrapolate on the rest (coverage.png): collect data that covers the task"
    ]


def test_the_report_and_every_evaluation_json_agree_on_episodes_and_numbers(tmp_path):
    """Three learners of one run (two SAC seeds among them) hold out the same episodes (one split
    per log), all of them scored: the report's nominal, oracle and learned numbers equal each
    learner's evaluation.json to the printed digit."""
    from learners.run_learner import run_lstsq, run_sac

    run = tmp_path / "run"
    log = collect(run / "logs" / "train.mcap", episodes=20)
    run_lstsq(LstsqConfig(), log, run / "learn" / "lstsq", quiet=True)
    for seed in (0, 1):
        config = load_config(
            SACConfig, overrides=[f"seed={seed}", "steps=60", "eval_every=30", "hidden_units=[16, 16]"]
        )
        run_sac(config, log, run / "learn" / f"sac-{seed}", quiet=True)
    build_report(run)
    report = json.loads((run / "report" / "metrics.json").read_text())["controllers"]
    scored = report["nominal"]["heldout_scored"]
    assert scored["episodes"] == 4 and scored["steps"] == 4 * 250  # 20 % of 20 episodes, every step
    for name in ("lstsq", "sac-0", "sac-1"):
        evaluation = json.loads((run / "learn" / name / "evaluation.json").read_text())
        assert evaluation["heldout_episodes"] == scored["list"], name
        assert evaluation["heldout_steps"] == scored["steps"], name
        for controller, ours in (("nominal", "nominal"), ("oracle", "oracle"), ("learned", name)):
            loss = evaluation["heldout_loss"][controller]
            assert f"{loss:.3e}" == f"{report[ours]['heldout_loss']:.3e}", (name, controller)
            e1 = evaluation["e1_return"][controller]
            assert f"{e1:.2f}" == f"{report[ours]['e1_planner']['tracking_return']:.2f}", (name, controller)


def test_a_learner_fitted_for_another_model_is_left_out_and_the_rest_reported(tmp_path, full_run):
    from learners.run_learner import run_lstsq

    run = tmp_path / "other-model"
    config = load_config(BicycleCollectConfig, overrides=["episodes=10", "model.l_r=0.8"])
    collect_bicycle(config, run / "logs" / "train.mcap", progress=False)
    shutil.copytree(full_run / "learn" / "lstsq", run / "learn" / "copied")  # fitted for l_r 0.5
    (run / "learn" / "copied" / "correction.json").write_text(
        json.dumps({**json.loads((full_run / "learn" / "lstsq" / "correction.json").read_text()),
                    "fitted_for": {"plant": "bicycle", "model": {"l_r": 0.5, "l_f": 1.0, "accel_gain": 1.0,
                                                                   "slip_rate_gain": 1.0, "drag": 0.0}}})
    )  # fmt: skip
    run_lstsq(LstsqConfig(), run / "logs" / "train.mcap", run / "learn" / "own", quiet=True)
    build_report(run)
    metrics = json.loads((run / "report" / "metrics.json").read_text())
    assert set(metrics["controllers"]) == {"nominal", "oracle", "own"}
    (line,) = [m for m in metrics["missing"] if m.startswith("learn/copied is left out")]
    assert "fitted for another nominal model (l_r 0.5 (here 0.8))" in line


def test_each_learner_is_scored_offline_beside_its_closed_loop_and_the_rule_names_its_choice(full_run):
    """The offline scores of every controller (the oracle left out) beside its mean tracked return,
    each score's rank correlation with it, and the rule's pick: the one of lowest 25-step open-loop
    error among laws that do not feed back on their actuators."""
    metrics = json.loads((full_run / "report" / "metrics.json").read_text())
    offline = metrics["offline"]
    assert set(offline["scores"]) == {"nominal", "lstsq", "sac-0", "sac-1"}
    tracked = {n: metrics["controllers"][n]["e1_tracked"]["tracking_return"] for n in offline["scores"]}
    assert offline["outcomes"] == pytest.approx(tracked)
    rows = offline["scores"]
    assert offline["chosen"] == min(rows, key=lambda n: rows[n]["open_loop_25"])
    assert all(r["feedback"] == 0 for r in rows.values())  # none reads the actuators' state
    rho = offline["spearman"]["open_loop_25"]
    assert rho is None or -1.0 <= rho <= 1.0
    text = (full_run / "report" / "report.md").read_text()
    assert "## Offline scores against the closed loop" in text and f"chose **{offline['chosen']}**" in text
    figure = full_run / "report" / "offline_scores.png"
    assert figure.stat().st_size > 10_000 and "(offline_scores.png)" in text
