"""Run a sweep (:mod:`learners.sweep`) on an engine: the local process pool or Ray Tune.

The one module that knows both engines, so the sweep core and the Ray engine depend on each other in
one direction only (``sweep_ray`` → ``sweep``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import polars as pl

from learners.learner_folder import RunDir
from learners.sweep import (
    Engine,
    asha_schedule,
    check_device,
    failed_record,
    load_sweep,
    plan_trials,
    read_record,
    run_local,
    summary_table,
    trial_table,
)
from lfbl_data.config import ConfigError
from lfbl_data.files import check_parents


def engine_of(name: str) -> Engine:
    if name == "local":
        return run_local
    from learners.sweep_ray import run_ray  # Ray only when asked for

    return run_ray


def run_sweep(
    sweep_file: Path,
    out: Path,
    engine: str = "local",
    workers: int | None = None,
    retry_failed: bool = False,
    progress: bool = True,
) -> pl.DataFrame:
    """Run (or resume) a sweep into ``out``; return the per-trial table (also in trials.csv)."""
    check_parents(out)
    sweep = load_sweep(sweep_file)
    if sweep.scheduler == "asha" and engine != "ray":
        raise ConfigError(
            f"sweep file '{sweep_file}': scheduler = 'asha' stops trials early through Ray Tune: add "
            "--engine ray (or use scheduler = 'fifo')"
        )
    if not sweep.log.exists():
        raise FileNotFoundError(
            f"the sweep's log '{sweep.log}' does not exist (set log = ... in {sweep_file})"
        )
    trials = plan_trials(sweep, out)  # every setting is checked before anything is written
    check_device(sweep_file, sweep, trials, engine)
    schedule = asha_schedule(trials) if sweep.scheduler == "asha" else None
    if engine == "ray":
        from collectors.collection.cluster import check_storage

        check_storage(out)
    text = Path(sweep_file).read_text()
    recorded = out / "sweep.toml"
    if recorded.exists() and recorded.read_text() != text:
        raise FileExistsError(
            f"{out} holds a different sweep (its sweep.toml differs from {sweep_file}): "
            "give another --out, or delete the folder to start over"
        )
    folder = RunDir(out)
    folder.claim()  # held until this function returns: a second sweep into this folder is refused
    recorded.write_text(text)
    (out / "plan.json").write_text(
        json.dumps({"learner": sweep.learner, "log": str(sweep.log), "trials": trials}, indent=2)
    )

    def finished(trial: dict[str, Any]) -> bool:
        record = read_record(trial)
        return record is not None and (record["status"] == "ok" or not retry_failed)

    pending = [t for t in trials if not finished(t)]
    workers = workers or os.cpu_count() or 1
    settings = len({t["setting_index"] for t in trials})
    print(
        f"sweep: {len(trials)} trials ({settings} settings × {len(sweep.seeds)} seeds) of lfbl-learn "
        f"{sweep.learner}; {len(trials) - len(pending)} finished, running {len(pending)} on the {engine} "
        f"engine with {workers} worker(s)",
        flush=True,
    )
    if pending:
        engine_of(engine)(pending, workers, out, progress, schedule)
    table = trial_table([read_record(t) or failed_record(t, "the engine returned no record") for t in trials])
    table.write_csv(out / "trials.csv")
    summary_table(table).write_csv(out / "summary.csv")
    return table
