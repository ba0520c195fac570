"""``lfbl-learn``: fit LFBL corrections from recorded logs."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from lfbl_data.cli import add_config_command, run_command
from lfbl_data.config import load_config


def _add_log_and_out(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log", required=True, type=Path, metavar="PATH.mcap", help="log to learn from")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")


def _parser() -> argparse.ArgumentParser:
    from learners.lstsq import LstsqConfig

    parser = argparse.ArgumentParser(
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
    _add_log_and_out(lstsq)

    from learners.preprocess import PreprocessConfig

    pre = add_config_command(
        commands,
        "preprocess",
        help="the CarRacing preprocessing net: (desired acceleration, speed) → (gas, brake)",
        description="Fit the preprocessing net on the holds of a 'lfbl-collect carracing' log; write "
        "metrics.csv (learning curve), model.pt (TorchScript), evaluation.json (held-out error, the "
        "best constant predictor's, and a closed-loop acceleration-tracking check on a straight).",
        config=PreprocessConfig(),
    )
    _add_log_and_out(pre)

    from learners.sac import SACConfig

    sac = add_config_command(
        commands,
        "sac",
        help="soft actor-critic (d3rlpy), offline from the log or online on the simulated plant",
        description="Learn the LFBL correction with SAC: offline from the log's transitions (residual "
        "framing) or online on the plant the log was recorded on. Writes metrics.csv, checkpoints, "
        "policy.pt and correction.json; --resume continues a run from its last checkpoint.",
        config=SACConfig(),
    )
    sac.add_argument("--log", type=Path, metavar="PATH.mcap", help="log to learn from (not with --resume)")
    sac.add_argument("--out", type=Path, metavar="DIR", help="output folder (not with --resume)")
    sac.add_argument("--mode", choices=("offline", "online"), help="overrides the config's mode")
    sac.add_argument("--seed", type=int, help="overrides the config's seed")
    sac.add_argument("--steps", type=int, help="gradient steps in all (with --resume: the new total)")
    sac.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR from its checkpoint")
    sac.add_argument(
        "--preset", choices=("paper",), help="start from the paper's SAC settings (then --config, --set)"
    )
    sac.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _read(path: Path):
    from lfbl_data import read_log

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = read_log(path)
    for warning in caught:
        print(f"lfbl-learn: warning: {warning.message}")
    return log


def print_comparison(comparison) -> None:
    d = comparison.as_dict()
    print("                  nominal      learned      oracle")
    loss = d["heldout_loss"]
    print(f"held-out loss   {loss['nominal']:.3e}   {loss['learned']:.3e}   {loss['oracle']:.3e}")
    ret = d["e1_return"]
    print(f"E1 return       {ret['nominal']:9.2f}    {ret['learned']:9.2f}    {ret['oracle']:9.2f}")
    print(
        f"gap closed: E1 return {100 * d['gap_closed_e1_return']:.2f} %, "
        f"held-out loss {100 * d['gap_closed_heldout_loss']:.2f} %"
    )


def _lstsq(args: argparse.Namespace) -> None:
    from collectors.controller import ControllerConfig, LinearizingController
    from learners.evaluate import compare, model_of, split_episodes
    from learners.lstsq import LstsqConfig, fit_lstsq
    from learners.run_dir import RunDir

    config = load_config(LstsqConfig, args.config, args.overrides)
    log = _read(args.log)
    train, heldout = split_episodes(log, config.holdout, config.seed)
    model = model_of(log)
    correction, stats = fit_lstsq(train, log.episodes, model, log.dt, config)
    run = RunDir(args.out)
    run.write_config(config, log=str(args.log))
    run.write_json("correction.json", correction.to_json())
    comparison = compare(
        LinearizingController(model, ControllerConfig(), correction=correction), log, heldout
    )
    run.write_json("evaluation.json", {**comparison.as_dict(), "fit": stats})
    run.append_metrics(
        {"step": 0, "wall_seconds": stats["fit_seconds"], "heldout_loss": comparison.heldout_loss["learned"]}
    )
    print(
        f"fitted {len(correction.names)}×3 weights per channel on {stats['rows']:,} steps "
        f"in {stats['fit_seconds']:.2f} s; wrote {run.correction}"
    )
    print_comparison(comparison)


def _sac(args: argparse.Namespace) -> None:
    import json

    from collectors.controller import ControllerConfig
    from collectors.corrections import learned_controller
    from learners.evaluate import compare, model_of
    from learners.sac import PRESETS, SACConfig, Trainer

    overrides = list(args.overrides)
    for name in ("mode", "seed", "steps"):
        if getattr(args, name) is not None:
            value = getattr(args, name)
            overrides.append(f'{name}="{value}"' if isinstance(value, str) else f"{name}={value}")
    if args.resume is not None:
        if args.log or args.out or args.config:
            raise FileExistsError(
                "--resume DIR takes its log and config from DIR: drop --log, --out, --config"
            )
        out = args.resume
        inputs = out / "inputs.json"
        if not inputs.is_file():
            raise FileNotFoundError(f"cannot resume: {inputs} does not exist (not an lfbl-learn sac folder?)")
        log_path = Path(json.loads(inputs.read_text())["log"])
        config = load_config(SACConfig, out / "config.toml", overrides)
    else:
        if args.log is None or args.out is None:
            raise FileNotFoundError("lfbl-learn sac needs --log PATH.mcap and --out DIR (or --resume DIR)")
        out, log_path = args.out, args.log
        files = ([PRESETS[args.preset]] if args.preset else []) + ([args.config] if args.config else [])
        config = load_config(SACConfig, files, overrides)
    log = _read(log_path)
    trainer = Trainer(config, log, out)
    if args.resume is None:
        trainer.run_dir.write_json("inputs.json", {"log": str(log_path.resolve())})
    result = trainer.run(resume=args.resume is not None, progress=not args.quiet)
    print(
        f"trained {result['steps']} steps in {result['wall_seconds']:.0f} s; held-out LFBL loss "
        f"{result['heldout_loss']:.3e}; wrote {trainer.run_dir.correction}"
    )
    _, heldout = trainer.train_steps, trainer.heldout
    learned = learned_controller(model_of(log), ControllerConfig(), trainer.run_dir.correction)
    comparison = compare(learned, log, heldout)
    trainer.run_dir.write_json("evaluation.json", {**comparison.as_dict(), "training": result})
    print_comparison(comparison)


def _preprocess(args: argparse.Namespace) -> None:
    from learners.preprocess import (
        TEST_PROFILE,
        PreprocessConfig,
        fit_preprocess,
        track_acceleration,
        training_samples,
        write_results,
    )
    from learners.run_dir import RunDir
    from lfbl_data import LogFormatError

    config = load_config(PreprocessConfig, args.config, args.overrides)
    log = _read(args.log)
    if log.metadata.get("lfbl.run", {}).get("plant_kind") != "carracing":
        raise LogFormatError(f"{args.log} is not a CarRacing log: record one with 'lfbl-collect carracing'")
    samples = training_samples(log)
    run = RunDir(args.out)
    run.write_config(config, log=str(args.log))
    print(f"fitting the preprocessing net on {samples.height:,} holds ...", flush=True)
    net, stats = fit_preprocess(samples, config, run.path)
    results = write_results(run.path, stats, track_acceleration(net, TEST_PROFILE))
    print(
        f"held-out pedal RMSE {results['heldout_rmse']:.4f} (best constant predictor "
        f"{results['constant_mse'] ** 0.5:.4f}); closed-loop acceleration tracking RMSE "
        f"{results['tracking_rmse']:.2f} units/s²; wrote {run.path / 'model.pt'}"
    )


def main() -> int:
    args = _parser().parse_args()
    handlers = {"lstsq": _lstsq, "sac": _sac, "preprocess": _preprocess}
    return run_command("lfbl-learn", lambda: handlers[args.command](args))


if __name__ == "__main__":
    raise SystemExit(main())
