"""Sweeps: learner settings × seeds, each trial a normal ``lfbl-learn`` run in its own folder.

A sweep file (TOML) names the learner, the log, the seeds and the settings to vary::

    learner = "sac"                 # lstsq | sac
    log = "runs/demo/logs/train.mcap"   # relative to the sweep file
    seeds = [0, 1, 2, 3, 4]
    search = "grid"                 # grid: every combination; random: `samples` draws
    scheduler = "fifo"              # fifo: every trial runs to the end; asha: Ray Tune's ASHA stops
                                    # the worst SAC trials early on their validation loss (--engine ray)
    [base]                          # settings every trial gets (any lfbl-learn key)
    steps = 3000
    [grid]
    critic_learning_rate = [1e-4, 3e-4]
    "problem.reward_scale" = [1e6, 1e7]
    [random]                        # search = "random": one distribution per key
    actor_learning_rate = { log_uniform = [1e-5, 1e-3] }

The output folder::

    DIR/sweep.toml        the sweep file as run (resuming refuses a different one)
    DIR/plan.json         every trial: id, setting, seed
    DIR/trials/ID/        the learner's run folder, plus trial.json (status ok|failed|stopped, reason,
                          metrics)
    DIR/trials.csv        one row per trial
    DIR/summary.csv       one row per setting: seeds, failures, mean, spread of the gap closed

A trial never raises: a learner that fails or diverges is recorded as failed with its reason, and the
sweep goes on. Running the same sweep into the same folder again skips finished trials (ok or failed;
``--retry-failed`` re-runs the failed ones) and starts interrupted ones over. Engines: a local process
pool (default, :func:`run_local`) and Ray Tune (:mod:`learners.sweep_ray`); both run :func:`run_trial`,
and :mod:`learners.sweep_engines` runs a sweep on either (engines depend on this core, never back).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
import multiprocessing
import shutil
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from tqdm import tqdm

from lfbl_data.config import ConfigError, as_override, load_config, read_toml

LEARNERS = ("lstsq", "sac")
DISTRIBUTIONS = ("uniform", "log_uniform", "integer", "choice")
METRICS = ("gap_closed_e1_return", "gap_closed_heldout_loss", "heldout_loss", "e1_return")
"""What trial.json records of a finished learner (the learned controller's, and the gaps it closed)."""
TRIAL_KEYS = ("id", "setting_index", "setting", "label", "seed")
"""What trial.json repeats of the trial's plan."""


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep file (see the module docstring)."""

    learner: str
    log: Path
    seeds: tuple[int, ...]
    search: str = "grid"
    scheduler: str = "fifo"
    samples: int = 4
    seed: int = 0
    """random search: seed of the draws"""
    base: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, list] = field(default_factory=dict)
    random: dict[str, dict] = field(default_factory=dict)


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables → dotted keys ({"problem": {"reward_scale": 1}} → {"problem.reward_scale": 1})."""
    flat: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict) and not (set(value) & set(DISTRIBUTIONS)):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _read_sweep_file(path: Path) -> dict:
    """The sweep file's TOML table, its top-level keys checked."""
    data = read_toml(path, "sweep file")
    known = {"learner", "log", "seeds", "search", "scheduler", "samples", "seed", "base", "grid", "random"}
    if unknown := sorted(set(data) - known):
        raise ConfigError(f"sweep file '{path}': unknown key(s) {unknown}; the keys are {sorted(known)}")
    return data


MAX_TRIALS = 100_000
"""Trials one sweep plans (each writes a folder): a grid beyond it is a typo, not a plan."""


def _checked_trials(path: Path, data: dict) -> tuple[list[int], str, str]:
    """The learner, log, seeds, search and scheduler checked; returns (seeds, search, scheduler)."""
    if data.get("learner") not in LEARNERS:
        raise ConfigError(
            f"sweep file '{path}': learner must be one of {LEARNERS}, got {data.get('learner')!r}"
        )
    if "log" not in data:
        raise ConfigError(f"sweep file '{path}' names no log: add log = \"PATH.mcap\" (or a folder of logs)")
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise ConfigError(
            f"sweep file '{path}': seeds must be a non-empty list of integers ≥ 0, e.g. [0, 1, 2]"
        )
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"sweep file '{path}': seeds {seeds} repeat a seed (a trial would count twice)")
    search = data.get("search", "grid")
    if search not in ("grid", "random"):
        raise ConfigError(f"sweep file '{path}': search must be 'grid' or 'random', got {search!r}")
    scheduler = data.get("scheduler", "fifo")
    if scheduler not in ("fifo", "asha"):
        raise ConfigError(f"sweep file '{path}': scheduler must be 'fifo' or 'asha', got {scheduler!r}")
    if scheduler == "asha" and data["learner"] != "sac":
        raise ConfigError(
            f"sweep file '{path}': scheduler = 'asha' stops trials on the metrics they report as they "
            "train; only sac does (lstsq fits in one solve): use scheduler = 'fifo'"
        )
    return seeds, search, scheduler


def load_sweep(path: Path) -> Sweep:
    """Read and check a sweep file; every problem is a :class:`ConfigError` naming the fix."""
    data = _read_sweep_file(path)
    seeds, search, scheduler = _checked_trials(path, data)
    grid = _flatten(data.get("grid", {}))
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"sweep file '{path}': grid.{key} must be a non-empty list of values")
    random = _random_table(path, data)
    if search == "random" and not random:
        raise ConfigError(f"sweep file '{path}': search = 'random' needs a [random] table of distributions")
    for key in ("samples", "seed"):
        value = data.get(key, 1)
        if isinstance(value, bool) or not isinstance(value, int) or value < (1 if key == "samples" else 0):
            raise ConfigError(
                f"sweep file '{path}': {key} must be a whole number ≥ {int(key == 'samples')}, got {value!r}"
            )
    if not isinstance(data["log"], str):
        raise ConfigError(f"sweep file '{path}': log must be a path string, got {data['log']!r}")
    settings = math.prod(len(v) for v in grid.values()) if search == "grid" else data.get("samples", 4)
    if settings * len(seeds) > MAX_TRIALS:
        raise ConfigError(
            f"sweep file '{path}' asks for {settings * len(seeds):,} trials ({settings:,} settings × "
            f"{len(seeds)} seeds), more than the {MAX_TRIALS:,} a sweep plans: narrow the grid, or use "
            "search = 'random' with fewer samples"
        )
    log = Path(data["log"])
    return Sweep(
        learner=data["learner"],
        log=log if log.is_absolute() else (Path(path).parent / log).resolve(),
        seeds=tuple(seeds),
        search=search,
        scheduler=scheduler,
        samples=data.get("samples", 4),
        seed=int(data.get("seed", 0)),
        base=_flatten(data.get("base", {})),
        grid=grid,
        random=random,
    )


def _random_table(path: Path, data: dict) -> dict[str, dict]:
    """The sweep file's [random] table, each key's distribution checked."""
    random = _flatten(data.get("random", {}))
    for key, spec in random.items():
        if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
            raise ConfigError(
                f"sweep file '{path}': random.{key} must be one of "
                + ", ".join(f"{{ {d} = [...] }}" for d in DISTRIBUTIONS)
            )
        if problem := _distribution_problem(*next(iter(spec.items()))):
            raise ConfigError(f"sweep file '{path}': random.{key}: {problem}")
    return random


def _distribution_problem(kind: str, args: Any) -> str:
    """What is wrong with a random-search distribution's arguments ('' when nothing is)."""
    if not isinstance(args, list) or not args:
        return f"{kind} needs a list, e.g. {{ {kind} = [1, 2] }}"
    if kind == "choice":
        return ""
    numbers = all(isinstance(a, int | float) and not isinstance(a, bool) and math.isfinite(a) for a in args)
    if len(args) != 2 or not numbers or args[0] > args[1]:
        return f"{kind} needs [low, high], two finite numbers with low ≤ high, got {args}"
    if kind == "log_uniform" and args[0] <= 0:
        return f"log_uniform needs low > 0 (it draws the logarithm), got {args}"
    if kind == "integer" and not all(isinstance(a, int) for a in args):
        return f"integer needs two whole numbers, got {args}"
    return ""


def _draw(rng: np.random.Generator, spec: dict) -> Any:
    ((kind, args),) = spec.items()
    if kind == "choice":
        return args[int(rng.integers(len(args)))]
    low, high = args
    if kind == "uniform":
        return float(rng.uniform(low, high))
    if kind == "log_uniform":
        return float(math.exp(rng.uniform(math.log(low), math.log(high))))
    return int(rng.integers(low, high + 1))


def settings_of(sweep: Sweep) -> list[dict[str, Any]]:
    """The settings the sweep tries, in order: the grid's combinations or the seeded random draws."""
    if sweep.search == "grid":
        return [
            dict(zip(sweep.grid, values, strict=True)) for values in itertools.product(*sweep.grid.values())
        ]
    rng = np.random.default_rng(sweep.seed)
    return [{key: _draw(rng, spec) for key, spec in sweep.random.items()} for _ in range(sweep.samples)]


def label_of(setting: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in setting.items()) or "base"


def _learner_config_class(learner: str) -> type:
    if learner == "lstsq":
        from learners.lstsq import LstsqConfig

        return LstsqConfig
    from learners.sac_config import SACConfig

    return SACConfig


def plan_trials(sweep: Sweep, out: Path) -> list[dict[str, Any]]:
    """One trial per setting × seed, as plain dicts (what a worker process or Ray receives). Every
    trial's settings are checked against the learner's config first, so a misspelt key stops the sweep
    before it starts."""
    trials = []
    for index, setting in enumerate(settings_of(sweep)):
        for seed in sweep.seeds:
            trial = {
                "id": f"s{index:03d}-seed{seed}",
                "setting_index": index,
                "setting": setting,
                "label": label_of(setting),
                "seed": seed,
                "learner": sweep.learner,
                "log": str(sweep.log),
                "out": str((out / "trials" / f"s{index:03d}-seed{seed}").resolve()),
                "overrides": [as_override(k, v) for k, v in {**sweep.base, **setting, "seed": seed}.items()],
            }
            try:
                load_config(_learner_config_class(sweep.learner), overrides=trial["overrides"])
            except ConfigError as err:
                raise ConfigError(f"sweep setting {label_of(setting)}: {err}") from None
            trials.append(trial)
    return trials


def check_device(sweep_file: Path, sweep: Sweep, trials: list[dict[str, Any]], engine: str) -> None:
    """Refuse ``device = cuda`` where the trials could not use it: Ray Tune gives each trial one CPU
    and no GPU, and the local engine needs CUDA on this machine."""
    if sweep.learner != "sac":
        return
    from learners.sac_config import SACConfig, cuda_missing

    if all(load_config(SACConfig, overrides=t["overrides"]).device == "cpu" for t in trials):
        return
    why = "Ray Tune trials are given one CPU and no GPU" if engine == "ray" else cuda_missing()
    if why:
        raise ConfigError(
            f"sweep file '{sweep_file}': device = cuda, but {why}: sweep on the CPU (device = \"cpu\", "
            "the default)" + (", or with --engine local on a GPU machine" if engine == "ray" else "")
        )


def run_trial(trial: dict[str, Any], on_evaluation: Callable[[dict], object] | None = None) -> dict[str, Any]:
    """Run one trial in its own folder and write its trial.json; never raises (a failure is recorded).
    A SAC trial passes each evaluation's metrics row to ``on_evaluation`` as it trains.

    Torch is held to one thread, so a trial gives the same numbers on any engine and worker count.
    """
    import torch

    torch.set_num_threads(1)
    out = Path(trial["out"])
    shutil.rmtree(out, ignore_errors=True)  # an interrupted trial starts over
    out.mkdir(parents=True)
    began = time.perf_counter()
    record: dict[str, Any] = {key: trial[key] for key in TRIAL_KEYS}
    try:
        config = load_config(_learner_config_class(trial["learner"]), overrides=trial["overrides"])
        with contextlib.redirect_stdout(io.StringIO()):
            if trial["learner"] == "lstsq":
                from learners.run_learner import run_lstsq

                evaluation = run_lstsq(config, Path(trial["log"]), out, quiet=True)
            else:
                from learners.run_learner import run_sac

                evaluation = run_sac(config, Path(trial["log"]), out, quiet=True, on_evaluation=on_evaluation)
        if "evaluate_by" in evaluation:  # nothing to score on without a simulated plant
            raise ValueError(
                "a sweep scores learners on the simulated bicycle (held-out states, E1); this log's "
                f"plant is not simulated: {evaluation['evaluate_by']}"
            )
        replayed = "e1_return" in evaluation  # a recorded plant is scored offline: no E1 to run
        record.update(
            status="ok",
            reason="",
            gap_closed_e1_return=evaluation["gap_closed_e1_return"] if replayed else None,
            gap_closed_heldout_loss=evaluation["gap_closed_heldout_loss"],
            heldout_loss=evaluation["heldout_loss"]["learned"],
            e1_return=evaluation["e1_return"]["learned"] if replayed else None,
        )
        if not all(record[m] is None or np.isfinite(record[m]) for m in METRICS):
            record.update(status="failed", reason="the learned controller's metrics are not finite")
    except Exception as err:  # recorded, so the sweep goes on
        record.update(status="failed", reason=f"{type(err).__name__}: {err}")
    record["wall_seconds"] = time.perf_counter() - began
    write_record(out, record)
    return record


def write_record(folder: Path, record: dict[str, Any]) -> None:
    tmp = folder / "trial.json.tmp"
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(folder / "trial.json")


def read_record(trial: dict[str, Any]) -> dict[str, Any] | None:
    try:
        return json.loads((Path(trial["out"]) / "trial.json").read_text())
    except (OSError, ValueError):
        return None


def failed_record(trial: dict[str, Any], reason: str, status: str = "failed") -> dict[str, Any]:
    """The record of a trial that could not write its own: its worker died (``failed``), or the
    engine's scheduler stopped it early (``stopped``)."""
    record = {key: trial[key] for key in TRIAL_KEYS}
    record.update(status=status, reason=reason, wall_seconds=None)
    Path(trial["out"]).mkdir(parents=True, exist_ok=True)
    write_record(Path(trial["out"]), record)
    return record


@dataclass(frozen=True)
class Schedule:
    """Early stopping on Ray Tune (``scheduler = "asha"``): ASHA on the trials' validation loss,
    reported at every evaluation, with rungs from ``grace_steps`` to ``max_steps`` training steps."""

    max_steps: int
    grace_steps: int


def asha_schedule(trials: list[dict[str, Any]]) -> Schedule:
    """The ASHA rungs of SAC trials: up to their most steps, from their shortest evaluation interval.

    Raises:
        ConfigError: a trial does not compute a validation loss (``select = "last"``).
    """
    configs = [load_config(_learner_config_class("sac"), overrides=t["overrides"]) for t in trials]
    if any(c.select != "best" for c in configs):
        raise ConfigError(
            "scheduler = 'asha' acts on the validation loss, which SAC computes with select = 'best' "
            "(the default): drop select = 'last' from the sweep"
        )
    return Schedule(max(c.steps for c in configs), min(c.eval_every for c in configs))


Engine = Callable[[list[dict[str, Any]], int, Path, bool, "Schedule | None"], None]


def run_local(
    trials: list[dict[str, Any]], workers: int, out: Path, progress: bool, schedule: Schedule | None = None
) -> None:
    """The default engine: a pool of ``workers`` spawned processes on this machine (no early stopping:
    ``schedule`` must be None)."""
    bar = tqdm(total=len(trials), unit="trial", disable=not progress, file=sys.stderr)
    failed = 0
    context = multiprocessing.get_context("spawn")  # fresh interpreters: no forked torch threads
    with bar, ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {pool.submit(run_trial, trial): trial for trial in trials}
        for future in as_completed(futures):
            try:
                record = future.result()
            except BrokenProcessPool as err:  # a worker died (killed, out of memory)
                record = failed_record(futures[future], f"worker process died: {err}")
            failed += record["status"] != "ok"
            bar.update()
            bar.set_postfix(failed=failed)


def trial_table(records: list[dict[str, Any]]) -> pl.DataFrame:
    rows = [
        {
            "id": r["id"],
            "setting": r["label"],
            "seed": r["seed"],
            "status": r["status"],
            "reason": r["reason"],
            **{m: r.get(m) for m in METRICS},
            "wall_seconds": r["wall_seconds"],
        }
        for r in records
    ]
    return pl.DataFrame(rows, schema_overrides={m: pl.Float64 for m in (*METRICS, "wall_seconds")})


def summary_table(trials: pl.DataFrame) -> pl.DataFrame:
    """Per setting: seeds run, failures, trials stopped early (ASHA), and mean, std, min, max of the
    gap closed (E1 return and held-out loss) over the seeds that finished."""
    ok = pl.col("status") == "ok"
    stats = []
    for metric in ("gap_closed_e1_return", "gap_closed_heldout_loss"):
        value = pl.col(metric).filter(ok)
        stats += [
            value.mean().alias(f"{metric}_mean"),
            value.std().alias(f"{metric}_std"),
            value.min().alias(f"{metric}_min"),
            value.max().alias(f"{metric}_max"),
        ]
    return trials.group_by("setting", maintain_order=True).agg(
        pl.len().alias("trials"),
        (pl.col("status") == "failed").sum().alias("failed"),
        (pl.col("status") == "stopped").sum().alias("stopped"),
        *stats,
        pl.col("wall_seconds").mean(),
    )


def _percent(row: dict[str, Any], metric: str, with_range: bool = False) -> str:
    mean, std = row[f"{metric}_mean"], row[f"{metric}_std"]
    if mean is None:
        return "—"
    text = f"{100 * mean:.1f}" + (f" ± {100 * std:.1f}" if std is not None else "") + " %"
    if with_range:
        text += f" [{100 * row[f'{metric}_min']:.1f}, {100 * row[f'{metric}_max']:.1f}]"
    return text


def format_summary(summary: pl.DataFrame) -> str:
    """The summary as a Markdown table (percent of the nominal → oracle gap closed)."""
    lines = [
        "| setting | seeds | failed | stopped early | E1 return gap closed: mean ± std [min, max] "
        "| held-out loss gap closed: mean ± std |",
        "|---|---:|---:|---:|---|---|",
    ]
    for row in summary.iter_rows(named=True):
        e1 = _percent(row, "gap_closed_e1_return", with_range=True)
        loss = _percent(row, "gap_closed_heldout_loss")
        lines.append(
            f"| {row['setting']} | {row['trials']} | {row['failed']} | {row['stopped']} | {e1} | {loss} |"
        )
    return "\n".join(lines)
