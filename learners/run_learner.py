"""One learner run, callable in-process: what ``lfbl-learn lstsq|sac`` and a sweep's trials run.

Each function reads the log, fits, writes the run folder (config.toml, metrics.csv, correction.json,
evaluation.json) and returns the evaluation (nominal, learned and oracle on held-out states and E1).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import polars as pl

from collectors.control.controller import LinearizingController
from collectors.control.corrections import learned_controller
from collectors.control.features import has_lag_state, has_measured
from collectors.plants.registry import plant_kind
from learners.evaluate import compare, controller_of, fitted_for, model_of, split_episodes
from learners.learning_log import read_learning_log, streamed_log
from learners.offline import SATURATION_LIMIT, gain_ratios, gain_saturation, offline_scores
from learners.streamed import MEMORY_GB
from lfbl_data import Log
from lfbl_data.errors import LfblError
from lfbl_data.files import sha256_of, write_text


def check_tasks(log: Log, tasks: tuple) -> None:
    """Refuse ``--task`` on a log whose plant cannot replay it (it would be left out of
    evaluation.json without a word): tasks are closed loops on the simulated bicycle."""
    kind = plant_kind(log.plant_kind)
    if tasks and not kind.simulated:
        raise LfblError(
            f"--task replays a task in closed loop on the simulated bicycle; this log's plant is "
            f"{log.plant_kind}, which no learner can replay: drop --task"
            + (f" (drive the correction instead: {DRIVE_IT})" if kind.evaluation == "drive" else "")
        )


DRIVE_IT = "lfbl-collect carracing --policy stack --controller DIR (make e3 does it on unseen tracks)"


def run_lstsq(
    config,
    log_path: Path,
    out: Path,
    quiet: bool = False,
    tasks: tuple = (),
    overwrite: bool = False,
    memory_gb: float = MEMORY_GB,
) -> dict:
    """Fit the least-squares correction (a :class:`~learners.lstsq.LstsqConfig`) and evaluate it
    (on E1 and on ``tasks``, :class:`collectors.collection.tasks.TaskFile`, where the plant is simulated);
    ``overwrite`` replaces a run already in ``out``. A folder larger than ``memory_gb`` allows is
    fitted a file at a time (:mod:`learners.streamed`), to the same weights."""
    from learners import streamed
    from learners.learner_folder import RunDir

    run = RunDir(out)
    run.check_new("lstsq", overwrite)  # before the work, not after it
    if streamed.streams(log_path, memory_gb):
        with streamed_log(log_path, not quiet) as files:
            check_tasks(files.log(pl.DataFrame()), tasks)
            fit = streamed.fitted_lstsq(resolved_target(config, files), files, memory_gb, not quiet)
    else:
        fit = _lstsq_in_memory(config, read_learning_log(log_path, progress=not quiet), tasks)
    log, heldout, config, correction, stats, coverage = fit
    with run.cleaned_on_failure():
        run.start("lstsq", overwrite)
        run.write_json("inputs.json", log_inputs(log_path, "lstsq"))
        run.write_config(config, log=str(log_path))
        run.write_json(
            "correction.json", {**correction.to_json(), "fitted_for": fitted_for(log), "coverage": coverage}
        )
        learned = LinearizingController(model_of(log), controller_of(log), correction=correction)
        evaluation = with_warnings(
            {**evaluate(learned, log, heldout, tasks), "fit": stats},
            *lstsq_warnings(stats),
            *feedback_warnings(learned),
        )
        loss = evaluation.get("heldout_loss", {}).get("learned", float("nan"))
        run.append_metrics(
            {"step": 0, "wall_seconds": stats["fit_seconds"], "heldout_loss": loss}, first=True
        )
        run.write_json("evaluation.json", evaluation)  # last: a folder with it holds a finished run
    if not quiet:
        print(
            f"fitted {len(correction.names)}×3 weights per channel on {stats['rows']:,} steps "
            f"in {stats['fit_seconds']:.2f} s; wrote {run.correction}"
        )
    return evaluation


def _lstsq_in_memory(config, log: Log, tasks: tuple):
    from collectors.control.coverage import data_coverage
    from learners.lstsq import fit_lstsq

    check_tasks(log, tasks)
    train, heldout = split_episodes(log, config.holdout, config.split_seed)
    config = resolved_target(config, log)
    correction, stats = fit_lstsq(train, log.episodes, model_of(log), log.dt, config, controller_of(log))
    return log, heldout, config, correction, stats, data_coverage(train).to_json()


def lstsq_warnings(stats: dict) -> list[str]:
    """A warning when the fitted α nears singular on the steps it was fitted on."""
    ratio = stats["min_det_ratio"]
    if ratio >= NEAR_SINGULAR:
        return []
    return [
        f"the fitted correction's α is near singular: det α / det α_m falls to {ratio:.2g} on its own "
        "training steps, so it asks for huge inputs there; on a measured log try lfbl-learn direct (it "
        "fits the loss itself and keeps α well conditioned), or raise ridge"
    ]


NEAR_SINGULAR = 0.05
"""lstsq warns where |det α_p / det α_m| falls below this on its training steps."""


def resolved_target(config, log: Log):
    """``target = "auto"``: the continuous-time target on a plant the learners simulate (the bicycle:
    noise-free states, so it recovers the exact correction), the discrete target otherwise. A
    recorded car's states carry measurement noise and CarRacing's Box2D positions jitter from step to
    step; the continuous target's 6 h_p/Δt² turns 1 mm of either into 15 m/s² of acceleration noise at
    Δt = 0.02 s (on CarRacing it made least squares leave the road: docs/experiments/e3-stack.md)."""
    import dataclasses

    if config.target != "auto":
        return config
    simulated = plant_kind(log.plant_kind).simulated
    return dataclasses.replace(config, target="continuous" if simulated else "discrete")


def evaluate(learned: LinearizingController, log: Log, heldout, tasks: tuple = ()) -> dict:
    """The learned controller against the nominal (and, on a simulated plant, the oracle): replayed
    on the simulated plant, or offline on the held-out logged steps (:mod:`learners.offline`); a
    CarRacing correction is also to be driven."""
    kind = plant_kind(log.plant_kind)
    if kind.simulated:
        episodes = sorted(heldout["episode"].unique().to_list())
        scores = compare(learned, log, heldout, tasks).as_dict()
        return {**scores, "heldout_steps": heldout.height, "heldout_episodes": episodes}
    nominal = LinearizingController(model_of(log), controller_of(log))
    scores, _ = offline_scores({"nominal": nominal, "learned": learned}, heldout, log.episodes, log.dt)
    scores["gap_closed_heldout_loss"] = scores["loss_cut"]["learned"]  # the oracle's loss taken as 0
    return {**scores, "evaluate_by": DRIVE_IT} if kind.evaluation == "drive" else scores


def nominal_warnings(evaluation: dict, learner: str = "") -> list[str]:
    """Warnings when the learned correction scores worse than the nominal model on held-out steps, and
    where its implied virtual input did not solve its law (``learner``: who fitted it, so the advice
    does not point a learner at itself)."""
    warnings = []
    unsolved = evaluation.get("implied_v_unsolved", {}).get("learned", {"steps": 0})
    if unsolved["steps"]:
        warnings.append(
            f"the virtual input the learned correction implies did not converge on {unsolved['steps']:,} of "
            f"{evaluation['heldout_steps']:,} held-out steps (input error up to "
            f"{unsolved['largest_input_error']:.3g}): its law is not invertible there, and its scores "
            "there are of the last iterate"
        )
    returns = {"E1": evaluation.get("e1_return", {})}
    returns |= {
        name: {k: t[k]["return"] for k in t if k != "gap_closed_return"}
        for name, t in evaluation.get("tasks", {}).items()
    }
    for task, r in returns.items():
        if r and r["learned"] < r["nominal"]:
            warnings.append(
                f"the learned correction tracks {task} worse than the nominal model (open-loop return "
                f"{r['learned']:.2f} against {r['nominal']:.2f}): drive {task} with the nominal model, or "
                "learn from a log whose states cover the task"
            )
    loss = evaluation.get("heldout_loss", {})
    learned, nominal = loss.get("learned", float("nan")), loss.get("nominal", float("nan"))
    if not learned > nominal:  # NaN compares False: a missing score warns elsewhere
        return warnings
    advice = (
        ""
        if learner == "direct"
        else ", or try lfbl-learn direct, which starts from the nominal and keeps it unless the data beats it"
    )
    warnings.append(
        f"the learned correction is worse than the nominal model on the held-out steps (loss "
        f"{learned:.3e}, {learned / nominal:.3g}× the nominal's {nominal:.3e}): drive with the nominal "
        f"model (no --controller){advice}"
    )
    return warnings


def feedback_warnings(learned: LinearizingController) -> list[str]:
    """A warning when the correction reads the actuators' own state (:data:`FEEDBACK_FEATURES`)."""
    from collectors.control.features import feedback_features

    used = feedback_features(learned)
    if not used:
        return []
    return [
        f"the correction reads {', '.join(used)}, the actuators' state, which the law's own commands set: "
        "in closed loop it feeds back on what it commands, which a log recorded under another law never "
        "shows, so its offline scores do not say how it drives (on CarRacing such a correction cut the "
        "one-step loss 48 % and spun the car); drive it on validation tracks first, or learn it without "
        "them (--set inputs=[...] or features=[...])"
    ]


def gain_warnings(learned: LinearizingController, log: Log, correction: Path) -> list[str]:
    """A warning when the law sits at its learner's gain bound (the correction file's ``gain_bound``)
    on :data:`learners.offline.SATURATION_LIMIT` of the log's steps or more (every tenth)."""
    from learners.choice import gain_bound

    if (bound := gain_bound(correction)) is None:
        return []
    steps = log.steps.gather_every(10)
    nominal = learned_controller(
        model_of(log), controller_of(log), None, plant=log.plant_kind,
        lag_state=has_lag_state(steps), measured=has_measured(steps),
    )  # fmt: skip
    share = gain_saturation(gain_ratios(learned, nominal, steps), bound)
    if not share >= SATURATION_LIMIT:
        return []
    return [
        f"the law sits at its input-gain bound ({bound:.3g}× the nominal's) on {share:.0%} of the log's "
        "steps: the fit wanted more gain than the bound allows and made up for it with its drift, which "
        "in closed loop acts on the law's own consequences (on the tyre car every such law learned from "
        "noisy odometry drove worse than the nominal: docs/experiments/tyres.md); lfbl-learn choose ranks "
        "it last. Smooth the log's states at import (align.smooth), or drive it on validation tracks first"
    ]


def with_warnings(evaluation: dict, *more: str, learner: str = "") -> dict:
    """``evaluation`` with its ``warnings`` (the learner's own, then the nominal check), as written to
    evaluation.json and printed by lfbl-learn."""
    return {**evaluation, "warnings": [*more, *nominal_warnings(evaluation, learner)]}


def run_ensemble(
    members: list[Path], log_path: Path, out: Path, tasks: tuple = (), overwrite: bool = False
) -> dict:
    """Average the corrections in ``members`` (learner folders or correction.json files) into one
    ``ensemble`` correction in ``out`` and score it on the steps every member held out."""
    import os

    from collectors.control.corrections import correction_path, ensemble_of, with_correction
    from collectors.control.fit_records import check_fit
    from learners.evaluate import common_heldout
    from learners.learner_folder import RunDir
    from lfbl_data.errors import LfblError

    files = [correction_path(m).resolve() for m in members]
    if len(files) < 2:
        raise LfblError("an ensemble needs at least two members: give --members DIR DIR ...")
    if repeated := next((f for f in files if files.count(f) > 1), None):
        raise LfblError(f"{repeated} is given twice in --members: an ensemble averages different members")
    correction = ensemble_of(files)  # every member checked before anything is written
    if inside := next((f for f in files if f.parent == Path(out).resolve()), None):
        raise LfblError(
            f"--out {out} is the folder of member {inside}: the ensemble would replace what it averages; "
            "give the ensemble a folder of its own"
        )
    run = RunDir(out)
    run.check_new("ensemble", overwrite)
    log = read_learning_log(log_path)
    check_tasks(log, tasks)
    for file in files:
        check_fit(file, log.plant_kind, model_of(log))
    learned = with_correction(model_of(log), controller_of(log), correction)
    heldout = common_heldout(log, {str(i): f for i, f in enumerate(files)})
    out_dir = Path(out).resolve()
    relative = [os.path.relpath(f, out_dir) for f in files]
    folders = [os.path.relpath(f.parent, out_dir) for f in files]
    with run.cleaned_on_failure():
        run.start("ensemble", overwrite)
        run.write_json("inputs.json", log_inputs(log_path, "ensemble"))
        run.write_json("correction.json", {"kind": "ensemble", "members": relative})
        write_text(
            out_dir / "config.toml",
            "# lfbl-learn ensemble: the mean of these corrections\n"
            f"members = {json.dumps(folders)}\n# inputs\n# log = {log_path}\n",
        )
        scores = {**evaluate(learned, log, heldout, tasks), "members": relative}
        evaluation = with_warnings(scores, *feedback_warnings(learned))
        run.write_json("evaluation.json", evaluation)
    return evaluation


def log_inputs(log_path: Path, learner: str) -> dict[str, str]:
    """What a learner learned from, written to its folder's inputs.json: which learner, the log and
    its SHA-256 (a resumed run checks it; the report names a learner fitted on another log)."""
    return {
        "learner": learner,
        "log": str(Path(log_path).resolve()),
        "log_sha256": log_digest(Path(log_path)),
    }


def log_digest(path: Path) -> str:
    """SHA-256 over a log's bytes (a folder: its log files in name order), so a resumed run can tell
    that its log is the one it started on."""
    files = sorted(path.glob("*.mcap")) + sorted(path.glob("*.mcap.part")) if path.is_dir() else [path]
    return sha256_of(files, names=True)


def resumed_log(out: Path) -> Path:
    """The log a run in ``out`` started on, refused if it changed since (a resumed run must see the
    same data, or it silently learns on a mixture)."""
    from learners.sac import CheckpointError

    try:
        inputs = json.loads((out / "inputs.json").read_text())
        log, digest = Path(inputs["log"]), inputs.get("log_sha256")
    except (OSError, ValueError, KeyError, TypeError):
        raise CheckpointError(f"cannot resume: {out / 'inputs.json'} is damaged; start a new run") from None
    if not log.exists():
        raise FileNotFoundError(f"cannot resume: the run's log {log} no longer exists")
    if digest is not None and log_digest(log) != digest:
        raise CheckpointError(
            f"cannot resume: the log {log} changed since the run began (its SHA-256 differs); "
            "start a new run on the new log with --log and --out"
        )
    return log


def exported_controller(log: Log, correction: Path) -> LinearizingController:
    """The log's nominal controller with a learner's exported correction, as the log's plant gives
    its features (CarRacing's lag state, an imported log's measured signals)."""
    return learned_controller(
        model_of(log),
        controller_of(log),
        correction,
        plant=log.plant_kind,
        lag_state=has_lag_state(log.steps),
        measured=has_measured(log.steps),
    )


def run_direct(
    config,
    log_path: Path | None,
    out: Path,
    resume: bool = False,
    quiet: bool = False,
    tasks: tuple = (),
    overwrite: bool = False,
    memory_gb: float = MEMORY_GB,
) -> dict:
    """Fit the direct-LFBL correction (a :class:`~learners.direct_model.DirectConfig`) in ``out``, or continue
    it (``resume``), then evaluate it like every learner; ``overwrite`` replaces a run in ``out``. A
    folder larger than ``memory_gb`` allows is trained on a file at a time (:mod:`learners.streamed`)."""
    import tempfile

    from learners import streamed
    from learners.direct_model import resolved

    log_path = _checkpointed_path("direct", log_path, out, resume, overwrite)
    if not streamed.streams(log_path, memory_gb):
        log = read_learning_log(log_path, progress=not quiet)
        return _run_direct(config, log, log_path, out, None, resume, quiet, tasks, overwrite)
    with (
        streamed_log(log_path, not quiet) as files,
        tempfile.TemporaryDirectory(prefix="lfbl-rows-") as spool,
    ):
        check_tasks(files.log(pl.DataFrame()), tasks)
        config = resolved(config, files.log(next(files.frames())))
        data = streamed.direct_data(config, files, memory_gb, not quiet, Path(spool))
        log = files.log(data.heldout_steps)
        return _run_direct(config, log, log_path, out, data, resume, quiet, tasks, overwrite)


def _run_direct(config, log: Log, log_path: Path, out: Path, data, resume, quiet, tasks, overwrite) -> dict:
    from learners.direct import DirectTrainer

    check_tasks(log, tasks)
    trainer = DirectTrainer(config, log, out, data)
    inputs = None if resume else log_inputs(log_path, "direct")
    if not quiet:
        print(budget_line(trainer), file=sys.stderr)
    with trainer.run_dir.cleaned_on_failure():
        result = trainer.run(resume=resume, progress=not quiet, inputs=inputs, overwrite=overwrite)
        if not quiet:
            print(
                f"trained {result['epochs']} epochs in {result['wall_seconds']:.0f} s (epoch "
                f"{result['selected_epoch']}: validation loss {result['validation_loss_vs_nominal']:.3g}× "
                f"the nominal's); wrote {trainer.run_dir.correction}"
            )
        return _evaluated(trainer, log, tasks, result, "direct")


def budget_line(trainer) -> str:
    """What a direct run's defaults chose for this log's size: epochs, rows each, gradient steps."""
    c, rows = trainer.config, trainer.train.rows
    per_epoch = min(rows, c.epoch_rows)
    steps = -(-per_epoch // c.batch_size)
    drawn = "every one" if per_epoch == rows else f"{per_epoch:,} of them (epoch_rows)"
    return (
        f"lfbl-learn direct: {rows:,} training steps; an epoch draws {drawn}: at most {c.max_epochs} "
        f"epochs of {steps:,} gradient steps ({c.max_epochs * steps:,}), stopping early on "
        f"{trainer.validation.rows:,} validation steps"
    )


def _checkpointed_path(learner: str, log_path: Path | None, out: Path, resume: bool, overwrite: bool) -> Path:
    """The log of a learner that checkpoints: the one a resumed run began on, or a new run's (its
    folder checked before the log is read)."""
    from learners.learner_folder import RunDir

    if resume:
        log_path = resumed_log(out)
    else:
        RunDir(out).check_new(learner, overwrite)
    if log_path is None:
        raise FileNotFoundError(f"lfbl-learn {learner} needs a log to learn from")
    return log_path


def _evaluated(trainer, log: Log, tasks: tuple, result: dict, learner: str) -> dict:
    """The exported correction scored like every learner's, on every held-out step; written to
    evaluation.json last (a folder with it holds a finished run)."""
    learned = exported_controller(log, trainer.run_dir.correction)
    fallback = (
        [
            f"no SAC policy beat the nominal model on the validation steps (the best, step "
            f"{result['selected_step']:,}, scored {result['best_validation_vs_nominal']:.3g}× its loss): "
            "correction.json is the nominal model (a zero correction); train longer, rescale "
            "problem.residual_scale, or try lfbl-learn direct"
        ]
        if result.get("exported") == "nominal"
        else []
    )
    scores = {**evaluate(learned, log, trainer.heldout_steps, tasks), "training": result}
    evaluation = with_warnings(
        scores,
        *fallback,
        *feedback_warnings(learned),
        *gain_warnings(learned, log, trainer.run_dir.correction),
        learner=learner,
    )
    trainer.run_dir.write_json("evaluation.json", evaluation)
    return evaluation


def run_sac(
    config,
    log_path: Path | None,
    out: Path,
    resume: bool = False,
    quiet: bool = False,
    tasks: tuple = (),
    on_evaluation=None,
    overwrite: bool = False,
    memory_gb: float = MEMORY_GB,
) -> dict:
    """Train SAC (a :class:`~learners.sac_config.SACConfig`) in ``out``, or continue it (``resume``: the log
    is the one the run recorded in inputs.json), then evaluate the exported correction;
    ``on_evaluation`` gets each evaluation's metrics row as training goes. From a folder larger than
    ``memory_gb`` allows, SAC learns from a seeded sample of its training episodes
    (:func:`learners.streamed.sac_split`)."""
    from learners import streamed
    from learners.sac import Trainer
    from learners.sac_config import refuse_unread

    if not resume:
        refuse_unread(config)
    log_path = _checkpointed_path("sac", log_path, out, resume, overwrite)
    if streamed.streams(log_path, memory_gb):
        with streamed_log(log_path, not quiet) as files:
            log, split = streamed.sac_split(config, files, memory_gb, not quiet)
    else:
        log, split = read_learning_log(log_path, progress=not quiet), None
    check_tasks(log, tasks)
    trainer = Trainer(config, log, out, split)
    inputs = None if resume else log_inputs(log_path, "sac")
    with trainer.run_dir.cleaned_on_failure():
        result = trainer.run(
            resume=resume, progress=not quiet, inputs=inputs, on_evaluation=on_evaluation, overwrite=overwrite
        )
        if not quiet:
            loss = f"held-out LFBL loss {result['heldout_loss']:.3e}; "
            seconds = f"{result['wall_seconds']:.0f} s"
            chosen = (
                " (exported the nominal model: no policy beat it on validation)"
                if result.get("exported") == "nominal"
                else ""
                if result["selected_step"] == result["steps"]
                else (f" (the policy of step {result['selected_step']}, the best on validation)")
            )
            wrote = trainer.run_dir.correction
            print(f"trained {result['steps']} steps in {seconds}{chosen}; {loss}wrote {wrote}")
        return _evaluated(trainer, log, tasks, result, "sac")
