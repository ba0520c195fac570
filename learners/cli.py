"""``lfbl-learn``: fit LFBL corrections from recorded logs."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from lfbl_data.cli import add_config_arguments, run_command
from lfbl_data.config import describe, load_config


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log", required=True, type=Path, metavar="PATH.mcap", help="log to learn from")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    add_config_arguments(parser)


def _parser() -> argparse.ArgumentParser:
    from learners.lstsq import LstsqConfig

    parser = argparse.ArgumentParser(
        prog="lfbl-learn",
        description="Fit LFBL corrections Δβ(x), Δα(x) from recorded logs; write a correction.json "
        "that 'lfbl-collect bicycle --controller' loads.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    lstsq = commands.add_parser(
        "lstsq",
        help="least-squares fit of Δβ, Δα linear in physics features (seconds)",
        description="Fit Δβ(x) = W_β φ(x), Δα(x) = W_α φ(x) by least squares from a log, then score "
        "nominal, learned and oracle controllers on held-out states and on E1.",
        epilog="settings (--set KEY=VALUE):\n" + "\n".join(describe(LstsqConfig())),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_common(lstsq)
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
    print(f"gap closed: E1 return {100 * d['gap_closed_e1_return']:.2f} %, "
          f"held-out loss {100 * d['gap_closed_heldout_loss']:.2f} %")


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
    comparison = compare(LinearizingController(model, ControllerConfig(), correction=correction), log, heldout)
    run.write_json("evaluation.json", {**comparison.as_dict(), "fit": stats})
    run.append_metrics(
        {"step": 0, "wall_seconds": stats["fit_seconds"], "heldout_loss": comparison.heldout_loss["learned"]}
    )
    print(f"fitted {len(correction.names)}×3 weights per channel on {stats['rows']:,} steps "
          f"in {stats['fit_seconds']:.2f} s; wrote {run.correction}")
    print_comparison(comparison)


def main() -> int:
    args = _parser().parse_args()
    handlers = {"lstsq": _lstsq}
    return run_command("lfbl-learn", lambda: handlers[args.command](args))


if __name__ == "__main__":
    raise SystemExit(main())
