"""``lfbl-report RUN_DIR``: turn a run folder into figures, metrics.json and report.md.

A run folder (docs/design.md) holds ``logs/*.mcap`` from lfbl-collect and ``learn/<learner>/`` from
lfbl-learn. The report replays nominal, oracle and every learned controller on E1 (open loop, the
paper's way, and tracked), logs each replay under ``report/replays/``, and computes every number it
states from those logs and from the training log's held-out states. Whatever is missing is named in
the report and in ``metrics.json["missing"]``; the rest is still reported.
"""

from __future__ import annotations

import json
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from analysis.carracing_report import build_carracing_section
from analysis.drive_scores import bicycle_section
from analysis.figures import (
    coverage_figure,
    covered_share,
    learning_curves_figure,
    paths_figure,
    preprocess_figure,
    score_figure,
    seed_spread_figure,
    step_loss_figure,
)
from analysis.recorded_report import build_recorded_section
from analysis.replay import Controller, replay
from analysis.report_markdown import POLICIES, gaps_closed, report_markdown
from analysis.summary import summarize
from collectors.collection.tasks import E1, TaskFile
from collectors.control.corrections import CorrectionFileError, learned_controller
from collectors.control.fit_records import check_fit
from collectors.plants.registry import plant_kind
from learners.evaluate import (
    common_heldout,
    controller_of,
    gap_closed,
    gap_significant,
    heldout_gap_note,
    limits_of,
    model_of,
    one_step_loss,
    plant_of,
)
from learners.run_learner import log_digest
from lfbl_data import Log, lfbl_loss, read_log
from lfbl_data.errors import LfblError
from lfbl_data.files import json_safe, write_text
from lfbl_data.tracking import episode_tracking


@dataclass
class RunContents:
    logs: dict[str, Log] = field(default_factory=dict)
    learners: dict[str, Path] = field(default_factory=dict)
    curves: dict[str, pl.DataFrame] = field(default_factory=dict)
    kinds: dict[str, tuple[str, int]] = field(default_factory=dict)
    preprocess: dict[str, Path] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _learner_kind(folder: Path) -> tuple[str, int]:
    """(kind, seed) of a learner folder, from its config.toml (sac-offline, sac-online, direct, lstsq)."""
    try:
        config = tomllib.loads((folder / "config.toml").read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return folder.name, 0
    kind = (
        f"sac-{config['mode']}"
        if "mode" in config
        else "ensemble"
        if "members" in config
        else "direct"
        if "polish_iterations" in config
        else "lstsq"
    )
    return kind, int(config.get("seed", 0))


def discover(run: Path, cache: Path) -> RunContents:
    found = RunContents()
    logs = run / "logs"
    folders = sorted(p for p in logs.glob("*") if p.is_dir() and any(p.glob("*.mcap")))  # fanned out
    paths = sorted(logs.glob("*.mcap")) + sorted(logs.glob("*.mcap.part")) + folders
    if not paths:
        found.missing.append("no logs in logs/ (run lfbl-collect bicycle --out RUN/logs/NAME.mcap)")
    for path in paths:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                found.logs[path.name] = read_log(path, cache_dir=cache)
            except Exception as err:  # a broken log is reported, the others still are
                found.missing.append(f"logs/{path.name} could not be read: {err}")
        found.warnings += [f"logs/{path.name}: {w.message}" for w in caught]
    learn = run / "learn"
    folders = sorted(p for p in learn.iterdir() if p.is_dir()) if learn.is_dir() else []
    if not folders:
        found.missing.append("no learners in learn/ (run lfbl-learn lstsq|sac --out RUN/learn/NAME)")
    for folder in folders:
        if (folder / "tracking.csv").is_file() and (folder / "evaluation.json").is_file():
            found.preprocess[folder.name] = folder
        elif (folder / "correction.json").is_file():
            found.learners[folder.name] = folder / "correction.json"
            found.kinds[folder.name] = _learner_kind(folder)
        else:
            found.missing.append(f"learn/{folder.name} has no correction.json (unfinished or failed run)")
        if (folder / "metrics.csv").is_file() and folder.name not in found.preprocess:
            # A CarRacing learner has no held-out replay: its column is all NaN, which polars reads as text.
            metrics = pl.read_csv(folder / "metrics.csv", schema_overrides={"heldout_loss": pl.Float64})
            if not {"step", "heldout_loss"} <= set(metrics.columns):
                continue  # a learner of its own kind: no learning curve to draw
            curve = metrics.filter(pl.col("heldout_loss").is_not_nan())
            if curve.height > 1:
                found.curves[folder.name] = curve
    return found


COVERED = 0.5
"""A task with less of its (V, β) path inside the training log's states than this is named."""


def coverage_warnings(training: tuple[str, Log], replayed: dict[str, Log]) -> list[str]:
    """A line per task whose oracle replay mostly visits (V, β) where the training log has no states:
    every learner extrapolates there, so its numbers on that task say little about the method."""
    name, log = training
    data = log.steps.select("x.V", "x.beta").to_numpy()
    lines = []
    for task, oracle in replayed.items():
        share = covered_share(data, oracle.steps.select("x.V", "x.beta").to_numpy())
        if share < COVERED:
            lines.append(
                f"{task}: only {100 * share:.0f} % of its steps (the oracle's replay) lie where "
                f"logs/{name} has states (V, β); the learners extrapolate on the rest (coverage.png): "
                "collect data that covers the task"
            )
    return lines


def fitted_elsewhere(found: RunContents, log_path: Path) -> list[str]:
    """A line per learner whose inputs.json names another log than the one the report scores it on
    (copied from another run, or fitted on another log): its numbers here are a transfer, not its
    own held-out episodes."""
    digest, lines = None, []
    for name, correction in found.learners.items():
        try:
            inputs = json.loads((correction.parent / "inputs.json").read_text())
        except (OSError, ValueError):
            continue  # a learner from before inputs.json: nothing to compare
        digest = digest or log_digest(log_path)
        if inputs.get("log_sha256") not in (None, digest):
            lines.append(
                f"learn/{name} was fitted on {inputs.get('log')}, not on logs/{log_path.name}: its "
                "held-out loss and returns here are on another log's episodes"
            )
    return lines


def drop_misfits(found: RunContents, log: Log | None) -> list[str]:
    """Leave out every learner fitted for another plant or nominal model than the log it is scored
    on (``log``, the bicycle training log, or else the first recorded log): its correction corrects
    another model's errors (a folder copied from another run). One line each, for the missing list."""
    log = log or next((g for g in found.logs.values() if g.plant_kind == "recorded"), None)
    if log is None:
        return []
    lines = []
    for name, path in list(found.learners.items()):
        try:
            check_fit(path, log.plant_kind, model_of(log))
        except CorrectionFileError as err:
            for table in (found.learners, found.kinds, found.curves):
                table.pop(name, None)
            lines.append(f"learn/{name} is left out: {err}")
    return lines


def training_log(found: RunContents) -> tuple[str, Log] | None:
    """The bicycle log learners learn from: the first with random exploration, else the first."""
    bicycle = {n: log for n, log in found.logs.items() if _simulated(log)}
    for name, log in bicycle.items():
        if log.run.policy == "random":
            return name, log
    return next(iter(bicycle.items()), None)


def _simulated(log: Log) -> bool:
    try:
        return plant_kind(log.plant_kind).simulated
    except LfblError:  # an unknown kind is reported by the summary, not replayed
        return False


def replay_metrics(log: Log) -> dict:
    row = episode_tracking(log.steps, log.episodes).row(0, named=True)
    loss = lfbl_loss(log.steps, log.episodes, log.dt)
    return {
        "tracking_return": row["tracking_return"],
        "final_position_error": row["final_position_error"],
        "mean_step_loss": float(np.nanmean(loss)),
    }


def build_report(run: Path, tasks: tuple[TaskFile, ...] = ()) -> Path:
    """Write ``run/report/`` and return the path of report.md; ``tasks`` are replayed beside E1."""
    run = Path(run)
    if not run.is_dir():
        raise FileNotFoundError(f"run folder '{run}' does not exist")
    out = run / "report"
    (out / "replays").mkdir(parents=True, exist_ok=True)
    found = discover(run, run / "cache")
    metrics: dict = {"run": str(run), "missing": found.missing, "warnings": found.warnings, "logs": {}}
    figures: dict[str, Path] = {}
    for name, log in found.logs.items():
        metrics["logs"][name] = summarize(log)
    chosen = training_log(found)
    found.missing += drop_misfits(found, chosen[1] if chosen else None)
    if chosen is not None:
        metrics["training_log"] = chosen[0]
        found.warnings += fitted_elsewhere(found, run / "logs" / chosen[0])
        metrics["controllers"] = _replay_section(chosen[1], found, out, figures)
        replayed = {"E1": read_log(out / "replays" / "oracle-planner.mcap")}
        if tasks:
            metrics["tasks"] = {t.name: _task_section(chosen[1], found, t, out, figures) for t in tasks}
            replayed |= {t.name: read_log(out / "replays" / f"{t.name}-oracle-planner.mcap") for t in tasks}
        figures["coverage"] = coverage_figure(chosen[1], replayed, out / "coverage.png")
        found.warnings += coverage_warnings(chosen, replayed)
        found.warnings += worse_than_nominal(metrics["controllers"], metrics.get("tasks", {}))
        _offline_section(chosen[1], found, metrics, out, figures)
        spread = metrics["seed_spread"] = seed_spread(found, metrics["controllers"], metrics.get("tasks", {}))
        if spread:
            figures["seed_spread"] = seed_spread_figure(spread, out / "seed_spread.png")
    carracing, offline, carracing_figures, problems = build_carracing_section(run, out, run / "cache")
    found.missing += problems
    recorded, recorded_figures = build_recorded_section(
        found.logs, found.learners, lambda log: common_heldout(log, found.learners), out
    )
    if recorded:
        metrics["recorded"] = recorded
        figures.update(recorded_figures)
        found.warnings += [
            f"learn/{name}: its held-out loss is {1 - cut:.3g}× the nominal model's (worse than none)"
            for name, cut in recorded["loss_cut"].items()
            if cut < 0
        ]
    if carracing:
        metrics["carracing"] = carracing
        metrics |= {"carracing_offline": offline} if offline else {}
        figures.update(carracing_figures)
    elif chosen is None and not recorded:
        found.missing.append("no readable bicycle log, so no replay: nothing to compare controllers on")
    for name, folder in found.preprocess.items():
        figures[f"preprocess_{name}"] = preprocess_figure(
            pl.read_csv(folder / "metrics.csv"),
            pl.read_csv(folder / "tracking.csv"),
            out / f"preprocess_{name}.png",
        )
        metrics.setdefault("preprocess", {})[name] = json.loads((folder / "evaluation.json").read_text())
    metrics["figures"] = {k: v.name for k, v in figures.items()}
    write_text(out / "metrics.json", json.dumps(json_safe(metrics), indent=2, allow_nan=False))
    report = out / "report.md"
    write_text(report, report_markdown(metrics))
    return report


def _offline_section(
    log: Log, found: RunContents, metrics: dict, out: Path, figures: dict[str, Path]
) -> None:
    """Every learner's offline scores beside its closed loop on E1 and the tasks, into ``metrics``
    (``offline``) and its figure into ``figures``; nothing with fewer than two learners."""
    tasks = metrics.get("tasks", {})
    heldout = common_heldout(log, found.learners)
    offline = bicycle_section(log, found.learners, metrics["controllers"], tasks, heldout)
    if offline:
        metrics["offline"] = offline
        figures["offline_scores"] = score_figure(
            offline["scores"], offline["outcomes"], "mean tracked return", out / "offline_scores.png"
        )


def _controllers(log: Log, found: RunContents) -> list[Controller]:
    """Nominal (the log's model), oracle (the plant) and every learner of the run."""
    plant, model = plant_of(log), model_of(log)
    controllers = [Controller("nominal", model), Controller("oracle", plant)]
    return controllers + [Controller(name, model, path) for name, path in found.learners.items()]


def _replays(controllers: list[Controller], plant, out: Path, task: TaskFile) -> dict[str, dict[str, Log]]:
    """Each controller replayed on ``task`` each way (POLICIES), logged under ``out/replays``."""
    return {
        policy: {c.name: replay(c, plant, policy, out / "replays", task) for c in controllers}
        for policy in POLICIES
    }


def _replay_section(log: Log, found: RunContents, out: Path, figures: dict[str, Path]) -> dict[str, dict]:
    """Nominal, oracle and every learner: held-out loss on the steps all learners held out, and E1
    replayed each way; draws the E1 figures into ``figures``. Returns the per-controller results."""
    plant = plant_of(log)
    controllers = _controllers(log, found)
    heldout = common_heldout(log, found.learners)
    results: dict[str, dict] = {}
    replays = _replays(controllers, plant, out, E1)
    rows = {}
    for c in controllers:
        controller = learned_controller(c.model, controller_of(log), c.correction, plant=log.plant_kind)
        loss = rows[c.name] = one_step_loss(controller, plant, heldout, log.dt, limits_of(log))
        results[c.name] = {"heldout_loss": float(np.mean(loss))}
        for policy in POLICIES:
            results[c.name][f"e1_{policy}"] = replay_metrics(replays[policy][c.name])
    significant = gap_significant(rows["nominal"] - rows["oracle"], heldout["episode"].to_numpy())
    losses = [results[k]["heldout_loss"] for k in ("nominal", "oracle")]
    note = heldout_gap_note(*losses, significant)
    for r in results.values():
        r["gap_closed"] = gaps_closed(r, results["nominal"], results["oracle"])
        r["heldout_gap_significant"] = significant
        if note:  # not a meaningful figure: none given, and the reason
            r["gap_closed"]["heldout_loss"] = None
            r["heldout_gap_note"] = note
    results["nominal"]["heldout_scored"] = {
        "episodes": heldout["episode"].n_unique(),
        "steps": heldout.height,
        "list": sorted(heldout["episode"].unique().to_list()),
    }
    for policy, label in POLICIES.items():
        figures[f"paths_{policy}"] = paths_figure(
            replays[policy], out / f"paths_{policy}.png", f"E1, plan followed {label}"
        )
    figures["step_loss"] = step_loss_figure(
        replays["planner"], out / "step_loss.png", "LFBL loss along the E1 episode (open loop)"
    )
    if found.curves:
        figures["learning_curves"] = learning_curves_figure(
            found.curves,
            results["nominal"]["heldout_loss"],
            results["oracle"]["heldout_loss"],
            out / "learning_curves.png",
        )
    return results


def seed_spread(found: RunContents, e1: dict, tasks: dict) -> dict[str, dict[str, dict]]:
    """Per task (E1 first) and learner kind run with two or more seeds: the open-loop gap closed by
    each seed, and their mean, standard deviation, min and max."""
    gaps = {"E1": {n: e1[n]["gap_closed"]["e1_planner_return"] for n in found.learners}}
    gaps |= {t: {n: r[n]["gap_closed"]["planner"] for n in found.learners} for t, r in tasks.items()}
    spread: dict[str, dict[str, dict]] = {}
    for task, by_learner in gaps.items():
        for kind in sorted({found.kinds[n][0] for n in by_learner}):
            seeds = {found.kinds[n][1]: g for n, g in by_learner.items() if found.kinds[n][0] == kind}
            if len(seeds) < 2:
                continue
            values = np.array(list(seeds.values()))
            spread.setdefault(task, {})[kind] = {
                "gap_closed": seeds,
                "mean": float(values.mean()),
                "std": float(values.std(ddof=1)),
                "min": float(values.min()),
                "max": float(values.max()),
            }
    return spread


def _task_section(log: Log, found: RunContents, task: TaskFile, out: Path, figures: dict[str, Path]) -> dict:
    """Every controller replayed on ``task`` both ways (open loop, tracked): returns, final errors,
    the gap each closes; its paths figure goes into ``figures``."""
    controllers = _controllers(log, found)
    replays = _replays(controllers, plant_of(log), out, task)
    results = {
        c.name: {policy: replay_metrics(replays[policy][c.name]) for policy in POLICIES} for c in controllers
    }
    for r in results.values():
        r["gap_closed"] = {
            p: gap_closed(
                r[p]["tracking_return"],
                results["nominal"][p]["tracking_return"],
                results["oracle"][p]["tracking_return"],
            )
            for p in POLICIES
        }
    figures[f"task_{task.name}"] = paths_figure(
        replays["planner"], out / f"task_{task.name}.png", f"task {task.name}, plan followed open loop"
    )
    return results


def worse_than_nominal(e1: dict, tasks: dict) -> list[str]:
    """A line per learner and task (E1 first) it tracks worse than the nominal model, open loop or
    through the tracker: there the learned correction makes the car worse than none."""
    runs = {"E1": {n: {p: r[f"e1_{p}"] for p in POLICIES} for n, r in e1.items()}} | tasks
    lines = []
    for task, results in runs.items():
        nominal = results["nominal"]
        for name, r in results.items():
            for policy, label in POLICIES.items():
                if (
                    name not in ("nominal", "oracle")
                    and r[policy]["tracking_return"] < nominal[policy]["tracking_return"]
                ):
                    lines.append(
                        f"learn/{name} tracks {task} ({label}) worse than the nominal model: return "
                        f"{r[policy]['tracking_return']:.2f} against {nominal[policy]['tracking_return']:.2f}"
                    )
    return lines
