"""Offline scores against the drive in a run's report (issue #38): each drive's controller scored
offline beside how it drove, the Spearman rank correlation of each score with the drive, and the
choice the rule (:func:`learners.choice.choose`) makes before any drive.
"""

from __future__ import annotations

import tomllib
import warnings
from pathlib import Path

import numpy as np
import polars as pl

from learners.choice import RULE, SCORES, Drive, choose, offline_rows, rank_correlations
from learners.evaluate import common_heldout
from lfbl_data import Log


def drive_of(log: Log, name: str, run: Path) -> Drive | None:
    """The controller a stack drive ran, from its run record; None when it is not the stack's or its
    correction file is gone (a drive recorded elsewhere: learn/NAME of the run is tried first)."""
    if log.run.policy != "stack" or not log.run.config:
        return None
    config = tomllib.loads(log.run.config)
    weight, covered = config.get("correction_weight", 1.0), config.get("correction_coverage", False)
    path = config.get("correction", "")
    if not path:
        return Drive(None)
    for candidate in (Path(path), run / "learn" / Path(path).name, run / "learn" / name):
        if (candidate / "correction.json").is_file() or candidate.is_file():
            return Drive(candidate, weight, covered)
    return None


def scoring_steps(log: Log) -> pl.DataFrame:
    """The held-out episodes of a learner's training log at the learners' default split (what
    :func:`learners.evaluate.common_heldout` gives without learners): steps no correction learned
    from that log was fitted on."""
    return common_heldout(log, {})


def scoring_log(run: Path, cache: Path) -> tuple[str, Log] | None:
    """The run's log the LFBL learners learn from: its stack drives with exploration under the
    nominal law (``stack-nominal`` first), not a pedal-hold log; None without one."""
    from lfbl_data import read_log

    paths = sorted((run / "logs").glob("*"), key=lambda p: p.name.removesuffix(".mcap") != "stack-nominal")
    for path in paths:
        if not (path.suffix == ".mcap" or (path.is_dir() and any(path.glob("*.mcap")))):
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                log = read_log(path, cache_dir=cache)
        except Exception:  # the summary names an unreadable log
            continue
        config = tomllib.loads(log.run.config) if log.run.config else {}
        if log.run.policy == "stack" and not config.get("correction") and not config.get("pedal_holds"):
            return path.name.removesuffix(".mcap"), log
    return None


def carracing_section(run: Path, logs: dict[str, Log], metrics: dict, cache: Path) -> dict:
    """Each stack drive's controller scored offline on the held-out episodes of the run's learning
    log, beside how it drove (mean score over its tracks), the rank correlation of each score with the
    drive, and the rule's choice; empty without a learning log or with fewer than two drives."""
    found = scoring_log(run, cache)
    drives = {name: d for name, log in logs.items() if (d := drive_of(log, name, run)) is not None}
    if found is None or len(drives) < 2:
        return {}
    name, log = found
    steps = scoring_steps(log)
    rows = offline_rows(drives, log, steps)
    outcome = {n: metrics[n]["mean_score"] for n in rows}
    return {"scoring_log": name, **_section(rows, steps, outcome, "mean score over the evaluation tracks")}


def bicycle_section(
    log: Log, learners: dict[str, Path], e1: dict, tasks: dict, heldout: pl.DataFrame
) -> dict:
    """The nominal and every learner scored offline on ``heldout`` (the steps every learner held out)
    beside how each drove closed loop (its mean tracked return over E1 and the ``--task`` tasks: the
    plan followed through the CARE tracker), the rank correlations and the rule's choice; empty with
    fewer than two learners. The oracle is left out: no user has it."""
    if len(learners) < 2:
        return {}
    drives = {"nominal": Drive(None)} | {name: Drive(path) for name, path in learners.items()}
    rows = offline_rows(drives, log, heldout)
    tracked = {n: [t[n]["tracked"]["tracking_return"] for t in tasks.values()] for n in rows}
    outcome = {n: float(np.mean([e1[n]["e1_tracked"]["tracking_return"], *tracked[n]])) for n in rows}
    label = "mean tracked return over E1" + (f" and {', '.join(tasks)}" if tasks else "")
    return {"scoring_log": "the training log", **_section(rows, heldout, outcome, label)}


def _section(rows: dict[str, dict], steps: pl.DataFrame, outcome: dict[str, float], label: str) -> dict:
    """The scores, the rank correlations with ``outcome`` and the rule's choice, as the report keeps them."""
    try:
        chosen, why = choose(rows)
    except ValueError as err:  # every drive's law feeds back on its actuators: nothing to choose
        chosen, why = None, str(err)
    best = max(outcome, key=outcome.get)
    return {
        "scoring_episodes": sorted(steps["episode"].unique().to_list()),
        "scoring_steps": steps.height,
        "scores": rows,
        "outcome": label,
        "outcomes": outcome,
        "spearman": rank_correlations(rows, outcome),
        "rule": RULE,
        "chosen": chosen,
        "why": why,
        "chosen_outcome": None if chosen is None else outcome[chosen],
        "best": best,
        "best_outcome": outcome[best],
    }


LABELS = {
    "one_step_loss": "one-step loss",
    "tail_loss": "tail loss (95 %)",
    "open_loop_5": "open loop 5",
    "open_loop_25": "open loop 25",
    "open_loop_50": "open loop 50",
    "tail_open_loop_50": "tail open loop 50 (95 %)",
    "feedback": "feedback",
    "gain": "input gain (× nominal)",
    "gain_distance": "|log input gain|",
    "gain_saturation": "at gain bound (share of steps)",
}


def _rho(value: float | None) -> str:
    return "—" if value is None else f"{value:+.2f}"


def offline_markdown(
    section: dict, results: dict[str, str], title: str = "### Offline scores against the drive"
) -> list[str]:
    """The table of offline scores beside each drive's ``results`` (a cell per controller), the rank
    correlations and the rule's choice."""
    if not section:
        return []
    rho = section["spearman"]
    lines = [
        "",
        title,
        "",
        f"Each controller scored offline, before any drive, on the {section['scoring_steps']:,} steps of "
        f"{section['scoring_log']}'s held-out episodes ({', '.join(map(str, section['scoring_episodes']))}): "
        "the one-step LFBL loss, its 95 % quantile, the open-loop position error after 5, 25 and 50 "
        "steps, that error's 95 % quantile after 50, and the law's feedback on its actuators' own state "
        "(the change of its command, in its spread, for a spread's change of each actuator-state input "
        "it reads; 0 where it reads none), its input gain against the nominal's, that gain's |log| and "
        "the share of steps where it sits at its learner's gain bound (0 where the learner sets none). "
        "Lower is better for each; ρ is Spearman's rank correlation "
        f"of −score with the {section['outcome']} (1: the score orders them as they drove).",
        "",
        "| controller | " + " | ".join(LABELS[s] for s in SCORES) + " | drive |",
        "|---|" + "---:|" * (len(SCORES) + 1),
    ]
    for name, row in section["scores"].items():
        cells = [f"{row.get(s, float('nan')):.4g}" for s in SCORES]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {results.get(name, '—')} |")
    lines.append("| ρ with the drive | " + " | ".join(_rho(rho[s]) for s in SCORES) + " | |")
    lines += [
        "",
        f"The rule ranks by {LABELS[section['rule']]} among the laws that neither feed back on their "
        "actuators nor sit at their gain bound on half the steps or more, then those at the bound, "
        f"then those that feed back, the least feedback first: ρ {_rho(rho.get('rule'))} (the "
        f"one-step loss's {_rho(rho['one_step_loss'])}).",
    ]
    if section["chosen"] is None:
        return [*lines, "", f"The rule chose none: {section['why']}.", ""]
    gap = section["best_outcome"] - section["chosen_outcome"]
    lines += [
        "",
        f"The rule chose **{section['chosen']}** before the drive: {section['why']}. It drove "
        f"{section['chosen_outcome']:.2f}; the best drive was {section['best']} at "
        f"{section['best_outcome']:.2f}" + (f" ({gap:.2f} better)." if gap > 0 else " (the rule's choice)."),
        "",
    ]
    return lines
