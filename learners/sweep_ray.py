"""The Ray Tune engine for sweeps (``lfbl-learn sweep --engine ray``; ``pip install 'lfbl[ray]'``).

Each trial is one Tune trial running :func:`learners.sweep.run_trial` with one CPU, so results equal
the local engine's. With ``RAY_ADDRESS`` set the sweep joins that cluster (its folder must then be
on a filesystem every node sees); otherwise it starts a local Ray instance for the sweep and shuts it
down after. Tune's own files go to ``DIR/ray/``; the trial records are the sweep's trial.json files.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from lfbl_data.errors import LfblError


class EngineMissing(LfblError):
    """The engine's package is not installed."""


def _trainable(config: dict[str, Any]) -> dict[str, Any]:
    """One trial; its metrics go back to Tune (``ResultGrid.get_best_result(metric=...)``, searchers)."""
    from learners.sweep import METRICS, run_trial

    record = run_trial(config["trial"])
    metrics = {m: record.get(m) for m in METRICS if record.get(m) is not None}
    return {"status_ok": record["status"] == "ok", **metrics}


def run_ray(trials: list[dict[str, Any]], workers: int, out: Path, progress: bool) -> None:
    try:
        import ray
        from ray import tune
    except ImportError:
        raise EngineMissing(
            "--engine ray needs Ray Tune, an optional extra: pip install 'lfbl[ray]' (or use --engine local)"
        ) from None
    from learners.sweep import failed_record, read_record

    address = os.environ.get("RAY_ADDRESS")
    started = not ray.is_initialized()
    if started:
        ray.init(
            address=address,
            num_cpus=None if address else workers,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
        )
    try:
        tuner = tune.Tuner(
            tune.with_resources(_trainable, {"cpu": 1}),
            param_space={"trial": tune.grid_search(trials)},
            tune_config=tune.TuneConfig(max_concurrent_trials=workers),
            run_config=tune.RunConfig(
                storage_path=str((out / "ray").resolve()), name="trials", verbose=1 if progress else 0
            ),
        )
        results = tuner.fit()
        for result in results:
            trial = result.config["trial"]
            if result.error is not None and read_record(trial) is None:
                failed_record(trial, f"Ray trial failed: {result.error}")
    finally:
        if started:
            ray.shutdown()
