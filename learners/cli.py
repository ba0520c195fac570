"""``lfbl-learn``: fit LFBL corrections from recorded logs."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import polars as pl

from learners.cli_arguments import (
    add_log_and_out,
    add_memory,
    add_overwrite,
    add_resumable,
    add_tasks,
    add_threads,
    check_memory,
    resumable,
    resumed_config,
)
from learners.printout import print_comparison
from lfbl_data.cli import Parser, add_config_command, run_command
from lfbl_data.config import ConfigError, load_config
from lfbl_data.errors import LfblError


def _parser() -> argparse.ArgumentParser:
    from learners.lstsq import LstsqConfig

    parser = Parser(
        prog="lfbl-learn",
        description="Fit LFBL corrections Δβ(x), Δα(x) from recorded logs; write a correction.json "
        "that 'lfbl-collect bicycle --controller' loads.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    lstsq = add_config_command(
        commands,
        "lstsq",
        help="least-squares fit of Δβ, Δα linear in physics features (seconds)",
        description="Fit Δβ(x) = W_β φ(x), Δα(x) = W_α φ(x) by least squares from a log, then score "
        "nominal, learned and oracle controllers on held-out states and on E1.",
        config=LstsqConfig(),
    )
    add_log_and_out(lstsq)
    add_tasks(lstsq)
    add_memory(lstsq)
    lstsq.add_argument("--quiet", action="store_true", help="no progress bar")

    from learners.preprocess import PreprocessConfig

    pre = add_config_command(
        commands,
        "preprocess",
        help="the CarRacing preprocessing net: (desired acceleration, speed) → (gas, brake)",
        description="Fit the preprocessing net on the holds of one or more 'lfbl-collect carracing' logs; "
        "write metrics.csv (learning curve), model.pt2 (torch.export), model.onnx, evaluation.json (held-out "
        "error, the best constant predictor's, and a closed-loop acceleration-tracking check on a straight).",
        config=PreprocessConfig(),
    )
    add_log_and_out(
        pre,
        logs_help="log(s) to learn from: a hold-random log, and a stack log driven with pedal_holds > 0 "
        "for holds at the stack's speeds",
    )

    _add_sac(commands)
    _add_direct(commands)
    _add_probe(commands)
    _add_sweep(commands)
    ensemble = commands.add_parser(
        "ensemble",
        help="average several learned corrections (e.g. SAC seeds) into one and score it",
        description="Write DIR/correction.json, the mean of the members' corrections (all structured, "
        "or all residual), and score it like any learner on the steps every member held out.",
    )
    ensemble.add_argument(
        "--members", required=True, nargs="+", type=Path, metavar="DIR", help="learner folders"
    )
    add_log_and_out(ensemble)
    add_tasks(ensemble)
    _add_choose(commands)
    _add_law(commands)
    return parser


def _add_law(commands: argparse._SubParsersAction) -> None:
    law = commands.add_parser(
        "law",
        help="export the whole linearizing law u(x, v) as one ONNX graph a car can run",
        description="Write the law u = [β_m + Δβ(x)] + [α_m + Δα(x)] v + Δu(x, v) of the log's nominal "
        "model with a learned correction (or none: the nominal law) as one ONNX graph (inputs x, the "
        "correction state, and v; output u), checked against the Python controller on every logged step "
        "(to 1e-6 relative to the size of the terms the law sums, else refused).",
    )
    law.add_argument("--controller", type=Path, metavar="CORRECTION", help="a correction (default: nominal)")
    law.add_argument("--log", required=True, type=Path, metavar="PATH", help="the log it was learned on")
    law.add_argument("--out", required=True, type=Path, metavar="FILE.onnx", help="where to write the law")
    add_overwrite(law)


def _law(args: argparse.Namespace) -> None:
    from learners.law_export import write_law

    r = write_law(args.controller, args.log, args.out, args.overwrite)
    difference, steps = r["largest_difference"], r["steps"]
    print(
        f"wrote {r['path']}: u(x, v) in {r['nodes']} nodes, x of {r['columns']} columns (metadata "
        f"lfbl.columns), equal to the Python controller to {difference:.1e} (relative) on the log's "
        f"{steps:,} steps"
    )


def _add_choose(commands: argparse._SubParsersAction) -> None:
    choose = commands.add_parser(
        "choose",
        help="rank learned corrections offline and name the one to drive (writes only --out)",
        description="Score the nominal law and each candidate on the log's episodes every candidate held "
        "out (one-step loss, open-loop error after 5, 25 and 50 steps, their tails, the law's "
        "feedback on its actuators' own state, its input gain and how often it sits at its learner's "
        "gain bound), and name the one the rule picks: the lowest 25-step open-loop error among the "
        "laws that neither read the actuators' own state nor sit at their gain bound on half the steps "
        "(the nominal included), then those at the bound, then the others by how much they feed back. "
        "docs/experiments/know-before-you-drive.md and docs/experiments/tyres.md measure how well each "
        "score predicts the drive.",
    )
    choose.add_argument("--log", required=True, type=Path, metavar="PATH", help="the candidates' log")
    choose.add_argument(
        "--candidates", required=True, nargs="+", type=Path, metavar="DIR", help="learner folders"
    )
    choose.add_argument("--json", action="store_true", help="print the result as JSON instead")
    choose.add_argument(
        "--out", type=Path, metavar="FILE.json", help="also write the result as JSON here (what was chosen, "
        "before any drive: python -m analysis.tyre_laps_report reads RUN/learn/choice.json)",
    )  # fmt: skip
    add_threads(choose)


def _choose(args: argparse.Namespace) -> None:
    import json

    from learners.choice import SCORES, choose_correction

    result = choose_correction(args.log, args.candidates)
    if args.out is not None:
        from lfbl_data.files import write_text

        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_text(args.out, json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(
        f"scored on {result['scoring_steps']:,} held-out steps (episodes "
        f"{', '.join(map(str, result['scoring_episodes']))}); lower is better:"
    )
    width = max(len(n) for n in result["scores"])
    print(f"  {'':{width}}  " + "  ".join(f"{s:>17}" for s in SCORES))
    for name, row in result["scores"].items():
        mark = "  <- chosen" if name == result["chosen"] else ""
        print(f"  {name:{width}}  " + "  ".join(f"{row[s]:>17.4g}" for s in SCORES) + mark)
    where = (
        "the nominal law (drive without --controller)"
        if result["chosen_path"] is None
        else result["chosen_path"]
    )
    print(f"chose {where}: {result['why']}")


def _add_sac(commands: argparse._SubParsersAction) -> None:
    from learners.sac_config import SACConfig

    sac = add_config_command(
        commands,
        "sac",
        help="soft actor-critic (d3rlpy), offline from the log or online on the simulated plant",
        description="Learn the LFBL correction with SAC: offline from the log's transitions (residual "
        "framing) or online on the plant the log was recorded on. Writes metrics.csv, checkpoints, "
        "policy.pt2, policy.onnx and correction.json; --resume continues a run from its last checkpoint.",
        config=SACConfig(),
    )
    add_resumable(sac)
    add_memory(sac)
    sac.add_argument("--mode", choices=("offline", "online"), help="overrides the config's mode")
    sac.add_argument("--steps", type=int, help="gradient steps in all (with --resume: the new total)")
    sac.add_argument("--device", choices=("cpu", "cuda"), help="where SAC trains (overrides the config)")
    sac.add_argument(
        "--preset", choices=("paper",), help="start from the paper's SAC settings (then --config, --set)"
    )


def _add_direct(commands: argparse._SubParsersAction) -> None:
    from learners.direct_model import DirectConfig

    direct = add_config_command(
        commands,
        "direct",
        help="gradient descent on the discrete LFBL loss itself (torch; an MLP or linear correction)",
        description="Fit the correction that minimizes the held-out criterion itself: the discrete LFBL "
        "loss of the virtual input the corrected law implies for each logged input. Early stopping on "
        "validation episodes; writes metrics.csv, checkpoint.pt, policy.pt2, policy.onnx and "
        "correction.json; --resume continues a run from its checkpoint.",
        config=DirectConfig(),
    )
    add_resumable(direct)
    add_memory(direct)


def _add_probe(commands: argparse._SubParsersAction) -> None:
    from learners.probe import ProbeConfig

    probe = add_config_command(
        commands,
        "probe",
        help="how much of the nominal's loss the log's signals can explain (a linear probe; writes nothing)",
        description="Fit the nominal model's error per step by ridge regression on the correction's inputs "
        "and on the previous steps' (history), and print each fit's held-out LFBL loss × the nominal's, "
        "beside the floor no virtual input goes below: where more history stops helping, the rest is not "
        "predictable from these signals. Scored on the held-out episodes the learners use (split_seed).",
        config=ProbeConfig(),
    )
    probe.add_argument("--log", required=True, type=Path, metavar="PATH.mcap", help="log to probe")
    probe.add_argument("--json", action="store_true", help="print the result as JSON instead")


def _add_sweep(commands: argparse._SubParsersAction) -> None:
    sweep = commands.add_parser(
        "sweep",
        help="a grid or random search of learner settings × seeds, on local processes or Ray Tune",
        description="Run one lfbl-learn lstsq|sac trial per setting and seed, each in DIR/trials/ID/, and "
        "write DIR/trials.csv and DIR/summary.csv (mean, spread and failures per setting; lfbl-report DIR "
        "draws them). A failing trial is recorded with its reason; running the same sweep into the same "
        "DIR again skips finished trials. The sweep file's format is in learners/sweep.py and the README.",
    )
    sweep.add_argument("--config", required=True, type=Path, metavar="SWEEP.toml", help="the sweep file")
    sweep.add_argument("--out", required=True, type=Path, metavar="DIR", help="the sweep's folder")
    sweep.add_argument(
        "--engine",
        choices=("local", "ray"),
        default="local",
        help="local: a process pool on this machine (default); ray: Ray Tune (pip install 'lfbl[ray]'; "
        "joins the cluster at RAY_ADDRESS if set, else starts a local instance)",
    )
    sweep.add_argument("--workers", type=int, help="trials run at once (default: the machine's cores)")
    sweep.add_argument("--retry-failed", action="store_true", help="re-run trials recorded as failed")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")


def _lstsq(args: argparse.Namespace) -> None:
    from collectors.collection.tasks import load_tasks
    from learners.lstsq import LstsqConfig
    from learners.run_learner import run_lstsq

    config = load_config(LstsqConfig, args.config, args.overrides)
    tasks = load_tasks(args.tasks)  # refused before anything is fitted
    memory = check_memory(args.memory)
    print_comparison(
        run_lstsq(
            config, args.log, args.out, args.quiet, tasks=tasks, overwrite=args.overwrite, memory_gb=memory
        )
    )


def _sac(args: argparse.Namespace) -> None:
    from collectors.collection.tasks import load_tasks
    from learners.run_learner import run_sac
    from learners.sac_config import PRESETS, RESUMABLE_SETTINGS, SACConfig, torch_device

    tasks = load_tasks(args.tasks)
    overrides = list(args.overrides)
    for name in ("mode", "seed", "steps", "device"):
        if getattr(args, name) is not None:
            value = getattr(args, name)
            overrides.append(f'{name}="{value}"' if isinstance(value, str) else f"{name}={value}")
    resumable(args, "lfbl-learn sac")
    memory = check_memory(args.memory)
    if args.resume is not None:
        config = resumed_config(SACConfig, args.resume, overrides, may_change=RESUMABLE_SETTINGS)
        torch_device(config.device)  # refused before anything is written
        evaluation = run_sac(
            config, None, args.resume, resume=True, quiet=args.quiet, tasks=tasks, memory_gb=memory
        )
    else:
        files = ([PRESETS[args.preset]] if args.preset else []) + ([args.config] if args.config else [])
        config = load_config(SACConfig, files, overrides)
        torch_device(config.device)
        evaluation = run_sac(
            config, args.log, args.out, quiet=args.quiet, tasks=tasks, overwrite=args.overwrite,
            memory_gb=memory,
        )  # fmt: skip
    print_comparison(evaluation)


def _direct(args: argparse.Namespace) -> None:
    from collectors.collection.tasks import load_tasks
    from learners.direct_model import DirectConfig
    from learners.run_learner import run_direct

    tasks = load_tasks(args.tasks)
    overrides = list(args.overrides) + ([f"seed={args.seed}"] if args.seed is not None else [])
    resumable(args, "lfbl-learn direct")
    memory = check_memory(args.memory)
    if args.resume is not None:
        config = resumed_config(DirectConfig, args.resume, overrides, may_change=("max_epochs",))
        evaluation = run_direct(
            config, None, args.resume, resume=True, quiet=args.quiet, tasks=tasks, memory_gb=memory
        )
    else:
        config = load_config(DirectConfig, args.config, overrides)
        config.refuse_unread([o.split("=", 1)[0].strip() for o in overrides])  # given, even at the default
        evaluation = run_direct(
            config,
            args.log,
            args.out,
            quiet=args.quiet,
            tasks=tasks,
            overwrite=args.overwrite,
            memory_gb=memory,
        )
    print_comparison(evaluation)


def _probe(args: argparse.Namespace) -> None:
    import json

    from learners.learning_log import read_learning_log
    from learners.probe import ProbeConfig, probe, probe_lines

    config = load_config(ProbeConfig, args.config, list(args.overrides))
    result = probe(read_learning_log(args.log), config)
    print(json.dumps(result, indent=2) if args.json else "\n".join(probe_lines(result)))


def _preprocess(args: argparse.Namespace) -> None:
    from learners.learner_folder import RunDir
    from learners.learning_log import read_learning_log
    from learners.preprocess import (
        TEST_PROFILE,
        PreprocessConfig,
        check_distinct_logs,
        check_samples,
        fit_preprocess,
        track_acceleration,
        training_samples,
        write_results,
    )
    from lfbl_data import LogFormatError

    config = load_config(PreprocessConfig, args.config, args.overrides)
    check_distinct_logs(args.log)
    run = RunDir(args.out)
    run.check_new("preprocess", args.overwrite)
    samples = []
    for path in args.log:
        log = read_learning_log(path, pedal_holds=True)
        if log.plant_kind != "carracing":
            raise LogFormatError(f"{path} is not a CarRacing log: record one with 'lfbl-collect carracing'")
        samples.append(training_samples(log))
    samples = pl.concat(samples)
    check_samples(samples)
    with run.cleaned_on_failure():
        run.start("preprocess", args.overwrite)
        run.write_config(config, log=" ".join(str(p) for p in args.log))
        print(f"fitting the preprocessing net on {samples.height:,} holds ...", flush=True)
        net, stats = fit_preprocess(samples, config, run.path)
        results = write_results(run.path, stats, track_acceleration(net, TEST_PROFILE))
    print(
        f"held-out pedal RMSE {results['heldout_rmse']:.4f} (best constant predictor "
        f"{results['constant_mse'] ** 0.5:.4f}); closed-loop acceleration tracking RMSE "
        f"{results['tracking_rmse']:.2f} units/s²; wrote {run.path / 'model.pt2'}"
    )
    for line in results["warnings"]:
        print(f"lfbl-learn: warning: {line}", file=sys.stderr)


def _ensemble(args: argparse.Namespace) -> None:
    from collectors.collection.tasks import load_tasks
    from learners.run_learner import run_ensemble

    tasks = load_tasks(args.tasks)
    print_comparison(run_ensemble(args.members, args.log, args.out, tasks, overwrite=args.overwrite))


def _sweep(args: argparse.Namespace) -> None:
    from learners.sweep import format_summary, summary_table
    from learners.sweep_engines import run_sweep

    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {args.workers}")
    trials = run_sweep(args.config, args.out, args.engine, args.workers, args.retry_failed, not args.quiet)
    for row in trials.filter(pl.col("status") != "ok").iter_rows(named=True):
        print(f"lfbl-learn: trial {row['id']} ({row['setting']}) {row['status']}: {row['reason']}")
    print(format_summary(summary_table(trials)))
    out = args.out
    print(f"wrote {out / 'summary.csv'} and {out / 'trials.csv'}; draw them with lfbl-report {out}")
    if failed := trials.filter(pl.col("status") == "failed").height:
        raise LfblError(
            f"{failed} of {trials.height} trials failed (their reasons above and in {out / 'trials.csv'}): "
            f"fix the cause, then lfbl-learn sweep --config {args.config} --out {out} --retry-failed"
        )


def _threads(args: argparse.Namespace) -> None:
    """One torch thread by default: on a machine whose other cores are busy, torch's default of one
    thread per core made each SAC update several times slower (6.6× for one d3rlpy update, measured)."""
    threads = 1 if getattr(args, "threads", None) is None else args.threads
    cores = os.cpu_count() or 1
    if not 1 <= threads <= cores:
        # more threads than cores only wait on each other (1,000 made 10 SAC updates take 8 s)
        raise ConfigError(f"--threads must be from 1 to this machine's {cores} cores, got {threads}")
    import torch

    torch.set_num_threads(threads)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    handlers = {
        "lstsq": _lstsq,
        "sac": _sac,
        "direct": _direct,
        "probe": _probe,
        "preprocess": _preprocess,
        "sweep": _sweep,
        "ensemble": _ensemble,
        "choose": _choose,
        "law": _law,
    }

    def run() -> None:
        if args.command != "sweep":  # sweep trials set their own (one each)
            _threads(args)
        handlers[args.command](args)

    return run_command("lfbl-learn", run)


if __name__ == "__main__":
    raise SystemExit(main())
