"""Messages that read right: a loss many times the nominal's is said as a multiple, a spread over one
episode is not printed as if measured, and a learner's advice never points at itself."""

from __future__ import annotations

from analysis.cli import loss_change
from learners.printout import print_comparison
from learners.run_learner import nominal_warnings


def test_a_loss_above_the_nominals_reads_as_a_multiple_not_a_negative_cut():
    assert loss_change(0.412) == "cut 41.2 % of the nominal's"
    assert loss_change(-3567.1) == "3.57e+03× the nominal's (worse)"
    assert loss_change(-0.5) == "1.5× the nominal's (worse)"


def test_the_worse_than_nominal_warning_suggests_direct_only_to_other_learners():
    worse = {"heldout_loss": {"learned": 2.0, "nominal": 1.0}}
    (lstsq,) = nominal_warnings(worse, "lstsq")
    (direct,) = nominal_warnings(worse, "direct")
    assert "try lfbl-learn direct" in lstsq
    assert "lfbl-learn direct" not in direct and direct.endswith("(no --controller)")


def _offline(episodes: list[int]) -> dict:
    spread = {"median": 1e-3, "std": 0.0, "step_trimmed_mean": 1e-3}
    return {
        "heldout_steps": 500,
        "heldout_loss": {"nominal": 2e-3, "learned": 1e-3},
        "open_loop_error": {"nominal": 0.3, "learned": 0.1},
        "open_loop_steps": 25,
        "episode_loss": {"nominal": spread, "learned": spread},
        "heldout_episodes": episodes,
    }


def test_a_spread_over_one_held_out_episode_is_not_printed_as_measured(capsys):
    print_comparison(_offline([3]))
    one = capsys.readouterr().out
    assert "std over episodes         n/a (one held-out episode)" in one and "0.000e+00" not in one
    print_comparison(_offline([3, 4]))
    assert "std over episodes         0.000e+00   0.000e+00" in capsys.readouterr().out
