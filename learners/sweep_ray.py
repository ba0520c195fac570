"""The Ray Tune engine for sweeps (``lfbl-learn sweep --engine ray``; ``pip install 'lfbl[ray]'``).

Each trial is one Tune trial running :func:`learners.sweep.run_trial` with one CPU, so results equal
the local engine's. A SAC trial reports its losses to Tune at every evaluation (``training_step``,
``validation_loss``, ``heldout_loss``), so Tune's schedulers and searchers can act on them; with
``scheduler = "asha"`` in the sweep file, ASHA stops the trials whose validation loss falls behind at
a rung, and they are recorded with status ``stopped``. With ``RAY_ADDRESS`` set the sweep joins that
cluster (its folder must then be on a filesystem every node sees); otherwise it starts a local Ray
instance for the sweep and shuts it down after. Tune's own files go to ``DIR/ray/``; the trial
records are the sweep's trial.json files.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from collectors.collection.cluster import import_ray, ray_session
from learners.sweep import METRICS, failed_record, read_record, run_trial


def progress_metrics(row: dict[str, Any]) -> dict[str, float]:
    """What a SAC trial reports to Tune at one evaluation (its metrics.csv row): the step and the
    finite losses."""
    losses = {k: float(row[k]) for k in ("validation_loss", "heldout_loss") if k in row}
    return {"training_step": int(row["step"]), **{k: v for k, v in losses.items() if math.isfinite(v)}}


def _trainable(config: dict[str, Any]) -> dict[str, Any]:
    """One trial; its metrics go back to Tune as it trains and at its end (schedulers, searchers,
    ``ResultGrid.get_best_result(metric=...)``)."""
    import ray
    from ray import tune

    last: dict[str, float] = {}

    def report(row: dict[str, Any]) -> None:
        last.update(progress_metrics(row))
        tune.report(dict(last))

    record = run_trial(config["trial"], on_evaluation=report)
    metrics = {m: record.get(m) for m in METRICS if record.get(m) is not None}
    node = ray.get_runtime_context().get_node_id()  # where it ran: a cluster's trials spread over nodes
    return {**last, "status_ok": record["status"] == "ok", "node_id": node, **metrics}


def stopped_reason(last: dict[str, Any], schedule) -> str:
    """Why ASHA stopped a trial, from the last metrics it reported."""
    step = last.get("training_step")
    loss = last.get("validation_loss")
    at = f" at step {step} of {schedule.max_steps}" if step is not None else ""
    because = f" (validation loss {loss:.3e})" if loss is not None else ""
    return f"stopped early by ASHA{at}{because}"


def run_ray(trials: list[dict[str, Any]], workers: int, out: Path, progress: bool, schedule=None) -> None:
    """Run the trials as Tune trials (ASHA early stopping with a :class:`learners.sweep.Schedule`)."""
    import_ray()  # the one-line error if Ray is missing
    from ray import tune

    if schedule is not None:
        # A trial that fails before its first evaluation reports no validation loss; ASHA passes over
        # such results, but Tune's strict check would stop the whole sweep on them.
        os.environ["TUNE_DISABLE_STRICT_METRIC_CHECKING"] = "1"
    with ray_session(workers):
        tuner = tune.Tuner(
            tune.with_resources(_trainable, {"cpu": 1}),
            param_space={"trial": tune.grid_search(trials)},
            tune_config=tune.TuneConfig(max_concurrent_trials=workers, scheduler=_scheduler(schedule)),
            run_config=tune.RunConfig(
                storage_path=str((out / "ray").resolve()), name="trials", verbose=1 if progress else 0
            ),
        )
        results = tuner.fit()
        for result in results:
            trial = result.config["trial"]
            if read_record(trial) is not None:
                continue
            if result.error is not None:
                failed_record(trial, f"Ray trial failed: {result.error}")
            elif schedule is not None:  # ended without a record of its own, no error: ASHA stopped it
                failed_record(trial, stopped_reason(result.metrics or {}, schedule), status="stopped")


def _scheduler(schedule):
    """ASHA on the validation loss for a :class:`learners.sweep.Schedule`; None: Tune's FIFO."""
    if schedule is None:
        return None
    from ray.tune.schedulers import ASHAScheduler

    return ASHAScheduler(
        time_attr="training_step",
        metric="validation_loss",
        mode="min",
        max_t=schedule.max_steps,
        grace_period=schedule.grace_steps,
        reduction_factor=2,
        stop_last_trials=False,  # a trial that reaches max_t ends on its own, after writing its record
    )
