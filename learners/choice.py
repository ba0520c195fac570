"""Choosing a correction before it is driven (issue #38): the offline scores a correction is ranked
by, how far each ranks corrections as the closed loop does, and the rule that picks one.

Every controller is scored on logged steps none of the candidates was fitted on
(:func:`learners.offline.drive_predictors`: the one-step LFBL loss and its tail, the open-loop
position error after 5, 25 and 50 steps and the tail of the last) plus ``feedback``, the law's pull
on the actuators' own state (:func:`feedback_gain`): a correction on the previous command or the
steering joint's angle feeds back on its own output in closed loop, a loop no log recorded under
another law shows. :func:`choose` is the rule; docs/experiments/know-before-you-drive.md measures it
against drives.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from scipy.stats import spearmanr

from collectors.control.controller import LinearizingController
from collectors.control.corrections import CorrectionFileError, correction_path, learned_controller
from collectors.control.features import (
    FEEDBACK_COLUMNS,
    correction_state,
    feedback_features,
    has_lag_state,
    has_measured,
)
from learners.offline import (
    SATURATION_LIMIT,
    drive_predictors,
    gain_distance,
    gain_ratios,
    gain_saturation,
    input_gain,
)
from lfbl_data import Log
from lfbl_data.schema import columns

SCORES = (
    "one_step_loss",
    "tail_loss",
    "open_loop_5",
    "open_loop_25",
    "open_loop_50",
    "tail_open_loop_50",
    "feedback",
    "gain",
    "gain_distance",
    "gain_saturation",
)
"""The offline scores ranked against the drive (lower is better for each)."""
RULE = "open_loop_25"
"""The score :func:`choose` ranks by (docs/experiments/know-before-you-drive.md measures it, issue #38)."""


@dataclass(frozen=True)
class Drive:
    """What a drive's controller was: its correction file (None: the nominal), weight and coverage."""

    correction: Path | None
    weight: float = 1.0
    covered: bool = False


def feedback_gain(controller: LinearizingController, steps: pl.DataFrame, spread: np.ndarray) -> float:
    """How much the law's command moves when the actuators' own state does: the mean over ``steps``
    of |Δu| (in units of each input's spread on the steps) for a one-spread change of each
    :data:`FEEDBACK_FEATURES` column the correction reads, summed over inputs and columns; 0 for a law
    that reads none."""
    if not feedback_features(controller):
        return 0.0
    x = correction_state(steps)
    v = steps.select(columns("v")).to_numpy()
    u = controller(x, v).u_cmd
    u_spread = np.maximum(u.std(axis=0), 1e-9)
    total = 0.0
    for column in (c for c in FEEDBACK_COLUMNS if c < x.shape[1] and np.isfinite(spread[c])):
        shifted = x.copy()
        shifted[:, column] += spread[column]
        total += float(np.nanmean(np.abs(controller(shifted, v).u_cmd - u) / u_spread, axis=0).sum())
    return total


def offline_rows(
    drives: dict[str, Drive], log: Log, steps: pl.DataFrame, strict: bool = False
) -> dict[str, dict]:
    """Per drive, the offline scores on ``steps`` (rows of ``log``) of the controller it ran: the log's
    nominal law with the drive's correction, weight and coverage. A correction the log cannot score
    (fitted for another plant or model, or on features the log lacks) is left out, or with ``strict``
    refused (its CorrectionFileError raised)."""
    from learners.evaluate import controller_of, model_of

    with warnings.catch_warnings():  # a column the log does not have (all NaN) has no spread: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        spread = np.nanstd(correction_state(steps), axis=0)
    rows = {}

    def law(drive: Drive) -> LinearizingController:
        return learned_controller(
            model_of(log), controller_of(log), drive.correction, plant=log.plant_kind,
            lag_state=has_lag_state(steps), measured=has_measured(steps),
            weight=drive.weight, covered=drive.covered,
        )  # fmt: skip

    nominal = law(Drive(None))
    for name, drive in drives.items():
        try:
            controller = law(drive)
        except CorrectionFileError:
            if strict:
                raise
            continue
        scores = drive_predictors(controller, steps, log.episodes, log.dt)
        ratios = gain_ratios(controller, nominal, steps)
        gain = input_gain(ratios)
        rows[name] = scores | {
            "feedback": feedback_gain(controller, steps, spread),
            "gain": gain,
            "gain_distance": gain_distance(gain),
            "gain_saturation": gain_saturation(ratios, gain_bound(drive.correction)),
        }
    return rows


def gain_bound(correction: Path | None) -> float | None:
    """The largest input gain the correction's learner allows (its file's ``gain_bound``), if any."""
    if correction is None:
        return None
    path = correction_path(correction)
    spec = json.loads(path.read_text())
    if not isinstance(spec, dict) or "gain_bound" not in spec:
        return None
    bound = spec["gain_bound"]
    # A bound that is not a gain would silently turn the rule's at-bound key off: refuse it.
    number = isinstance(bound, int | float) and not isinstance(bound, bool)
    if not number or not math.isfinite(bound) or bound <= 0:
        raise CorrectionFileError(
            f"'{path}' has gain_bound = {json.dumps(bound)}, which is not a positive number: it is the "
            "largest input gain the learner allowed (direct writes e^gain_range); refit the correction "
            "or delete the key if its learner sets no bound"
        )
    return float(bound)


def rule_key(row: dict, score: str = RULE) -> float:
    """What the rule ranks a controller by, lower first: its ``score`` where its law neither feeds back
    on the actuators' own state nor sits at its learner's gain bound on :data:`SATURATION_LIMIT` of
    the steps or more; after every such law, those at their bound, by how often; last those that
    feed back."""
    feedback, saturation = row.get("feedback", 0.0), row.get("gain_saturation", 0.0)
    if feedback > 0:
        return FEEDBACK_RANK + feedback
    return GAIN_RANK + saturation if saturation >= SATURATION_LIMIT else float(row.get(score, np.nan))


GAIN_RANK = 1e11
"""Where :func:`rule_key` starts ranking the laws at their gain bound (above any open-loop error)."""
FEEDBACK_RANK = 1e12
"""Where :func:`rule_key` starts ranking the laws that feed back (above every other)."""


def rank_correlations(rows: dict[str, dict], outcome: dict[str, float]) -> dict[str, float | None]:
    """Spearman's ρ of −score with ``outcome`` over the rows that have both, per score and for the
    rule's ranking (``rule``: :func:`rule_key`); None where fewer than three rows or a constant column
    leave it undefined."""
    names = [n for n in rows if n in outcome and np.isfinite(outcome[n])]
    results = np.array([outcome[n] for n in names], dtype=float)
    columns = {score: [rows[n].get(score, np.nan) for n in names] for score in SCORES}
    columns["rule"] = [rule_key(rows[n]) for n in names]
    result: dict[str, float | None] = {}
    for score, column in columns.items():
        values = np.array(column, dtype=float)
        ok = np.isfinite(values)
        if ok.sum() < 3 or np.ptp(values[ok]) == 0 or np.ptp(results[ok]) == 0:
            result[score] = None
            continue
        result[score] = float(spearmanr(-values[ok], results[ok]).statistic)
    return result


def choose(rows: dict[str, dict], score: str = RULE) -> tuple[str, str]:
    """(name, why) of the row the rule picks before any drive (the first by :func:`rule_key`): among
    the controllers whose law neither reads the actuators' own state (``feedback`` 0) nor sits at its
    gain bound (:data:`SATURATION_LIMIT`), the lowest ``score``."""
    keys = {n: rule_key(r, score) for n, r in rows.items()}
    safe = {n: k for n, k in keys.items() if k < GAIN_RANK}
    if not safe:
        raise ValueError(
            "no controller to choose from: every one feeds back on its actuators' own state or sits at "
            "its gain bound"
        )
    best = min(safe, key=safe.get)
    why = f"the lowest {score.replace('_', ' ')} ({safe[best]:.4g})"
    bounded = sorted(n for n, k in keys.items() if GAIN_RANK <= k < FEEDBACK_RANK)
    feedback = sorted(n for n, k in keys.items() if k >= FEEDBACK_RANK)
    reasons = [
        *(
            [f"{', '.join(bounded)} (at its gain bound on ≥ {SATURATION_LIMIT:.0%} of the steps)"]
            if bounded
            else []
        ),
        *([f"{', '.join(feedback)} (feeds back on its actuators)"] if feedback else []),
    ]
    if reasons:
        why += f" of the {len(safe)} whose law is safe to rank by it (left out: {'; '.join(reasons)})"
    return best, why


def choose_correction(log_path: Path, candidates: list[Path]) -> dict:
    """Score the nominal and each candidate learner folder on the log's episodes every candidate held
    out, and apply the rule: what ``lfbl-learn choose`` prints.

    Raises:
        LfblError: no candidate, a candidate given twice, or one that is not a learner's folder.
    """
    from learners.evaluate import common_heldout
    from learners.learning_log import read_learning_log
    from lfbl_data.errors import LfblError

    if not candidates:
        raise LfblError("give the learner folders to choose from: --candidates DIR [DIR ...]")
    files = {Path(c).name: correction_path(c) for c in candidates}
    if len(files) < len(candidates):
        raise LfblError("two candidates share a folder name: give each learner a folder of its own")
    for file in files.values():
        if not file.is_file():
            raise FileNotFoundError(
                f"no correction.json in '{file.parent}': give learner folders from lfbl-learn"
            )
    log = read_learning_log(log_path, prog="lfbl-learn choose")
    steps = common_heldout(log, files)
    drives = {"nominal": Drive(None)} | {name: Drive(file) for name, file in files.items()}
    rows = offline_rows(drives, log, steps, strict=True)
    chosen, why = choose(rows)
    return {
        "log": str(log_path),
        "scoring_episodes": sorted(steps["episode"].unique().to_list()),
        "scoring_steps": steps.height,
        "scores": rows,
        "rule": RULE,
        "chosen": chosen,
        "chosen_path": None if chosen == "nominal" else str(files[chosen].parent),
        "why": why,
    }
