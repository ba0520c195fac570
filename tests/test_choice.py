"""Choosing a correction before it is driven: rank correlations, the rule, the law's feedback on its
actuators, and ``lfbl-learn choose`` (issue #38)."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from collectors.control.controller import LinearizingController
from collectors.control.corrections import CorrectionFileError, LinearStructuredCorrection
from collectors.control.features import correction_state
from collectors.plants.carracing import CARRACING_MODEL, LAG_STATE
from learners.choice import choose, feedback_gain, gain_bound, rank_correlations
from learners.offline import gain_ratios, gain_saturation, input_gain
from tests.helpers import run_cli


def test_rank_correlation_is_one_where_the_score_orders_the_drives_and_undefined_where_it_cannot():
    rows = {
        n: {"open_loop_25": s, "one_step_loss": 1.0}
        for n, s in zip("abcd", (0.1, 0.2, 0.3, 0.4), strict=True)
    }
    rho = rank_correlations(rows, {"a": 940.0, "b": 935.0, "c": 930.0, "d": 900.0})
    assert rho["open_loop_25"] == pytest.approx(1.0)
    assert rho["one_step_loss"] is None  # a constant score orders nothing
    reversed_ = rank_correlations(rows, {"a": 900.0, "b": 930.0, "c": 935.0, "d": 940.0})
    assert reversed_["open_loop_25"] == pytest.approx(-1.0)
    assert rank_correlations(dict(list(rows.items())[:2]), {"a": 1.0, "b": 2.0})["open_loop_25"] is None


def test_the_rule_takes_the_lowest_error_among_laws_that_do_not_feed_back_on_their_actuators():
    rows = {
        "nominal": {"open_loop_25": 0.9, "feedback": 0.0},
        "direct": {"open_loop_25": 0.6, "feedback": 0.5},
        "lstsq": {"open_loop_25": 0.8, "feedback": 0.0},
    }
    chosen, why = choose(rows)
    assert chosen == "lstsq" and "left out: direct" in why
    # The rule's ranking puts the law that feeds back last: ρ 1 where that one drove worst.
    rho = rank_correlations(rows, {"nominal": 930.0, "direct": 900.0, "lstsq": 935.0})
    assert rho["rule"] == pytest.approx(1.0) and rho["open_loop_25"] == pytest.approx(-0.5)
    with pytest.raises(ValueError, match="feeds back"):
        choose({"direct": rows["direct"]})


def test_the_rule_ranks_a_law_at_its_gain_bound_after_the_others():
    """A law at its learner's gain bound on most steps goes after every law that is not, however far
    its input gain (a law at 3.9× below its bound is ranked by its score)."""
    rows = {
        "nominal": {"open_loop_25": 0.9, "feedback": 0.0, "gain": 1.0, "gain_saturation": 0.0},
        "direct": {"open_loop_25": 0.4, "feedback": 0.0, "gain": 4.05, "gain_saturation": 0.9},
        "gentle": {"open_loop_25": 0.7, "feedback": 0.0, "gain": 3.9, "gain_saturation": 0.1},
        "lagged": {"open_loop_25": 0.3, "feedback": 0.2, "gain": 1.0, "gain_saturation": 0.0},
    }
    chosen, why = choose(rows)
    assert chosen == "gentle"
    assert "direct (at its gain bound on ≥ 50% of the steps)" in why and "lagged (feeds back" in why
    chosen, _ = choose({"direct": rows["direct"], "nominal": rows["nominal"]})
    assert chosen == "nominal"
    with pytest.raises(ValueError, match="gain bound"):
        choose({"direct": rows["direct"]})


def lag_steps(n: int = 200) -> pl.DataFrame:
    """Steps shaped like a CarRacing stack log's: the model state, v, u and the actuators' readings."""
    rng = np.random.default_rng(0)
    frame = {f"x.{k}": rng.normal(size=n) for k in ("p_x", "p_y", "psi")}
    frame |= {"x.V": rng.uniform(20, 80, n), "x.beta": rng.normal(0, 0.05, n)}
    frame |= {"v.a_x": rng.normal(size=n), "v.a_y": rng.normal(size=n), "episode": np.zeros(n, dtype=int)}
    frame |= {f"command.{c}": rng.uniform(0, 1, n) for c in ("gas", "brake", "steer")}
    frame |= {"extra.steer_angle": rng.normal(0, 0.1, n), "extra.omega_rl": rng.uniform(0, 5, n)}
    frame["extra.omega_rr"] = frame["extra.omega_rl"]
    return pl.DataFrame(frame)


def test_feedback_is_the_commands_change_for_a_spreads_change_of_the_previous_command():
    """Δβ_accel = w·prev_gas: a spread's change of prev_gas moves the command by w·spread, in units
    of the command's own spread (closed form); a law on the model state alone has none."""
    steps = lag_steps()
    x = correction_state(steps)
    assert x.shape[1] == 5 + len(LAG_STATE)
    spread = np.nanstd(x, axis=0)
    w = 7.0
    offset = np.array([[w], [0.0]])
    law = LinearizingController(
        CARRACING_MODEL, correction=LinearStructuredCorrection(("prev_gas",), offset, np.zeros((2, 2, 1)))
    )
    u = law(x, steps.select("v.a_x", "v.a_y").to_numpy()).u_cmd
    expected = w * spread[5] / u[:, 0].std()
    assert feedback_gain(law, steps, spread) == pytest.approx(expected, rel=1e-9)
    plain = LinearStructuredCorrection(("V",), offset, np.zeros((2, 2, 1)))
    assert feedback_gain(LinearizingController(CARRACING_MODEL, correction=plain), steps, spread) == 0.0


def test_lfbl_learn_choose_names_the_candidate_the_rule_picks_and_refuses_a_folder_without_one(
    tmp_path, fixture_log
):
    for name, extra in (("plain", []), ("ridged", ["--set", "ridge=1000"])):
        fit = run_cli(
            "learners.cli", "lstsq", "--log", str(fixture_log), "--out", str(tmp_path / name), *extra
        )
        assert fit.returncode == 0, fit.stderr
    args = ["learners.cli", "choose", "--log", str(fixture_log), "--candidates"]
    result = run_cli(*args, str(tmp_path / "plain"), str(tmp_path / "ridged"), "--json")
    assert result.returncode == 0, result.stderr
    chosen = json.loads(result.stdout)
    rows = chosen["scores"]
    assert set(rows) == {"nominal", "plain", "ridged"}
    assert chosen["chosen"] == min(rows, key=lambda n: rows[n]["open_loop_25"])
    saved = tmp_path / "choice" / "choice.json"
    text = run_cli(*args, str(tmp_path / "plain"), str(tmp_path / "ridged"), "--out", str(saved))
    assert text.returncode == 0 and f"chose {chosen['chosen_path'] or 'the nominal'}" in text.stdout
    assert json.loads(saved.read_text())["chosen"] == chosen["chosen"]  # --out: the same choice, kept
    missing = run_cli(*args, str(tmp_path / "plain"), str(tmp_path / "none"))
    assert missing.returncode == 2 and "no correction.json" in missing.stderr
    assert missing.stderr.count("\n") == 1
    # A candidate this log cannot score is refused with its own reason, in one line.
    lagged = tmp_path / "lagged"
    lagged.mkdir()
    spec = json.loads((tmp_path / "plain" / "correction.json").read_text())
    (lagged / "correction.json").write_text(json.dumps({**spec, "features": ["V", "prev_gas"]} | {
        "offset": [[0.0, 0.0], [0.0, 0.0]], "gain": [[[0.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]],
    }))  # fmt: skip
    refused = run_cli(*args, str(tmp_path / "plain"), str(lagged))
    assert refused.returncode == 2 and "CarRacing's lag features" in refused.stderr
    assert refused.stderr.count("\n") == 1
    # A gain bound that is not a positive number would turn the at-bound key off unseen: refused.
    (lagged / "correction.json").write_text(json.dumps({**spec, "gain_bound": -2.0}))
    bad = run_cli(*args, str(lagged))
    assert bad.returncode == 2 and "gain_bound = -2.0, which is not a positive number" in bad.stderr
    assert bad.stderr.count("\n") == 1


@pytest.mark.parametrize("bound", [-2.0, 0, "4", None, True, float("inf")])
def test_a_gain_bound_that_is_not_a_positive_number_is_refused(tmp_path, bound):
    (tmp_path / "correction.json").write_text(json.dumps({"kind": "structured-linear", "gain_bound": bound}))
    with pytest.raises(CorrectionFileError, match="is not a positive number"):
        gain_bound(tmp_path)
    (tmp_path / "correction.json").write_text(json.dumps({"kind": "structured-linear", "gain_bound": 4.0}))
    assert gain_bound(tmp_path) == 4.0


def test_the_reports_table_and_figure_show_every_score_beside_the_drive_and_the_rules_choice(tmp_path):
    from analysis.drive_scores import offline_markdown
    from analysis.figures import score_figure
    from learners.choice import SCORES

    rows = {
        "nominal": dict.fromkeys(SCORES, 0.9) | {"feedback": 0.0, "gain_saturation": 0.0},
        "lstsq": dict.fromkeys(SCORES, 0.8) | {"feedback": 0.0, "gain_saturation": 0.0},
        "direct-lag": dict.fromkeys(SCORES, 0.5) | {"feedback": 1.2},
    }
    outcome = {"nominal": 935.0, "lstsq": 936.0, "direct-lag": 910.0}
    chosen, why = choose(rows)
    section = {
        "scoring_log": "stack-nominal", "scoring_episodes": [0, 3], "scoring_steps": 1200, "scores": rows,
        "outcome": "mean score", "spearman": rank_correlations(rows, outcome), "rule": "open_loop_25",
        "chosen": chosen, "why": why, "chosen_outcome": outcome[chosen],
        "best": "lstsq", "best_outcome": 936.0,
    }  # fmt: skip
    text = "\n".join(offline_markdown(section, {n: f"{v:.1f}" for n, v in outcome.items()}))
    assert "| direct-lag | 0.5 | 0.5 |" in text and "| 910.0 |" in text
    assert "ρ +1.00 (the one-step loss's -0.50)" in text  # the rule orders all three as they drove
    assert "chose **lstsq**" in text and "(the rule's choice)" in text
    figure = score_figure(rows, outcome, "mean score", tmp_path / "scores.png")
    assert figure.stat().st_size > 10_000


def test_a_report_whose_every_law_feeds_back_says_the_rule_chose_none():
    from analysis.drive_scores import _section, offline_markdown
    from learners.choice import SCORES

    rows = {n: dict.fromkeys(SCORES, s) | {"feedback": f} for n, s, f in (("a", 0.5, 1.0), ("b", 0.6, 0.5))}
    steps = pl.DataFrame({"episode": [0, 0, 1]})
    section = {"scoring_log": "log", **_section(rows, steps, {"a": 900.0, "b": 930.0}, "mean score")}
    assert section["chosen"] is None and section["best"] == "b"
    assert "The rule chose none: no controller to choose from" in "\n".join(offline_markdown(section, {}))


@pytest.mark.parametrize("k", [0.5, 2.0, 4.0])
def test_the_input_gain_is_how_many_times_as_hard_the_law_drives_an_input(k):
    """Δα's second row (k − 1) times the nominal's: the slip rate is driven k times as hard for the
    same v (closed form: α_m's second row is (−sin θ, cos θ) / (k_b V)), the acceleration as hard."""
    steps = lag_steps()
    kb = CARRACING_MODEL.slip_rate_gain
    gain = np.zeros((2, 2, 2))
    gain[1, 0, 0], gain[1, 1, 1] = -(k - 1) / kb, (k - 1) / kb
    names = ("sin_theta_over_V", "cos_theta_over_V")
    law = LinearizingController(
        CARRACING_MODEL, correction=LinearStructuredCorrection(names, np.zeros((2, 2)), gain)
    )
    nominal = LinearizingController(CARRACING_MODEL)
    ratios = gain_ratios(law, nominal, steps)
    assert input_gain(ratios) == pytest.approx(max(k, 1.0), rel=1e-9)
    assert input_gain(gain_ratios(nominal, nominal, steps)) == pytest.approx(1.0)
    # at a learner's bound of 4×, the law with k = 4 sits on it at every step, the others at none
    assert gain_saturation(ratios, 4.0) == (1.0 if k == 4.0 else 0.0)
    assert gain_saturation(ratios, None) == 0.0


def test_the_gain_distance_counts_half_as_far_off_as_twice():
    from learners.offline import gain_distance

    assert gain_distance(1.0) == 0.0
    assert gain_distance(2.0) == pytest.approx(gain_distance(0.5)) == pytest.approx(np.log(2.0))
    assert gain_distance(4.32) > gain_distance(1.46) > gain_distance(1.0)
