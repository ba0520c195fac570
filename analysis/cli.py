"""``lfbl-report``: a run folder's report (figures, metrics.json, report.md), or log summaries."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from analysis.summary import format_summary, summarize
from collectors.collection.tasks import add_task_argument
from lfbl_data import read_log
from lfbl_data.cli import Parser, run_command
from lfbl_data.errors import LfblError
from lfbl_data.files import json_safe


def loss_change(cut: float) -> str:
    """A loss cut as a reader says it: "cut 41.2 % of the nominal's", or, for a loss above the
    nominal's, how many times it is ("3.57e+03× the nominal's (worse)", not "cut -356710.4 %")."""
    return f"cut {100 * cut:.1f} % of the nominal's" if cut >= 0 else f"{1 - cut:.3g}× the nominal's (worse)"


def _parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="lfbl-report",
        description=(
            "Given a sweep folder (from lfbl-learn sweep): draw the robustness figure and summary table. "
            "Given a run folder (logs/, learn/): replay nominal, oracle and every learned controller "
            "on E1, and write RUN/report/ with PNG figures, metrics.json and report.md. Given .mcap "
            "logs: print a summary of each (episodes, steps, clipping, the V → 0 guard, the discrete "
            "LFBL loss ‖B̄v − H‖² per step, tracking for planned episodes)."
        ),
    )
    parser.add_argument("paths", nargs="+", type=Path, metavar="RUN_DIR|LOG.mcap", help="run folder or logs")
    parser.add_argument("--cache", type=Path, metavar="DIR", help="keep a Parquet copy of each log here")
    parser.add_argument("--json", action="store_true", help="print the numbers as JSON")
    add_task_argument(parser, "a run folder: also replay every controller on this task")
    return parser


def _run_report(run: Path, tasks: tuple = ()) -> None:
    from analysis.report import build_report

    print(f"lfbl-report: replaying controllers and drawing figures for {run} ...", flush=True)
    report = build_report(run, tasks)
    metrics = json.loads((report.parent / "metrics.json").read_text())
    for line in metrics["missing"]:
        print(f"lfbl-report: missing: {line}", file=sys.stderr)
    for line in metrics["warnings"]:
        print(f"lfbl-report: warning: {line}", file=sys.stderr)
    if scored := metrics.get("controllers", {}).get("nominal", {}).get("heldout_scored"):
        note = metrics["controllers"]["nominal"].get("heldout_gap_note")
        print(
            f"  held-out: {scored['episodes']} episodes ({scored['steps']:,} steps), the same for every row"
            + (f"; gap closed {note}" if note else "")
        )
    for name, r in metrics.get("controllers", {}).items():
        closed = r["gap_closed"]["e1_planner_return"]
        print(
            f"  {name:<16} held-out loss {_number(r['heldout_loss'], '.3e')}   E1 open-loop return "
            f"{_number(r['e1_planner']['tracking_return'], '9.2f')}   gap closed "
            f"{_number(None if closed is None else 100 * closed, '6.1f')} %"
        )
    for task, results in metrics.get("tasks", {}).items():
        for name, r in results.items():
            closed, value = r["gap_closed"]["planner"], r["planner"]["tracking_return"]
            print(
                f"  {name:<16} task {task}: open-loop return {_number(value, '9.2f')}"
                f"   gap closed {_number(None if closed is None else 100 * closed, '6.1f')} %"
            )
    recorded = metrics.get("recorded")
    for name, loss in (recorded or {}).get("heldout_loss", {}).items():
        cut = recorded["loss_cut"].get(name)
        print(
            f"  {name:<16} recorded car, held-out loss {loss:.3e}"
            + ("" if cut is None else f"   {loss_change(cut)}")
        )
    for name, r in metrics.get("carracing", {}).items():
        print(
            f"  CarRacing {name:<12} score {_number(r['mean_score'], '6.1f')} ± "
            f"{_number(r['std_score'], '5.1f')} (min {_number(r['min_score'], '6.1f')}) "
            f"on {r['episodes']} tracks, laps "
            f"{r['laps_completed']}/{r['episodes']}, off-track (all/any wheels, centre) "
            f"{r['off_track']}/{r['wheel_off']}/{r['centre_off']}, stuck {r['stuck']}, recoveries "
            f"{r['recoveries']}, mean LFBL loss per "
            f"step {_number(r['mean_step_loss'], '.3e')}"
        )
    print(f"report: {report} (figures and metrics.json beside it)")


def _number(value: float | None, spec: str) -> str:
    """A metric as text; metrics.json holds null where a number is undefined (no LFBL loss for a
    driver that does not linearize, no gap where nominal equals oracle)."""
    return "—" if value is None else format(value, spec)


def _sweep_report(folder: Path) -> None:
    from analysis.sweep_report import build_sweep_report

    report, table = build_sweep_report(folder)
    print(table)
    print(f"report: {report} (robustness.png beside it)")


RUN_PARTS = ("logs", "learn", "eval")
"""What makes a folder a run folder (any one of them)."""


def _kinds(paths: list[Path]) -> tuple[list[Path], list[Path], list[Path]]:
    """Split the arguments into sweep folders, run folders and logs (a folder of .mcap files is one
    log); anything else is refused before any report is written."""
    from analysis.sweep_report import is_sweep

    sweeps, runs, logs = [], [], []
    for path in paths:
        if not path.exists():
            raise FileNotFoundError(f"{path} does not exist: give a run folder, a sweep folder or .mcap logs")
        if not path.is_dir():
            logs.append(path)
        elif is_sweep(path):
            sweeps.append(path)
        elif any((path / part).is_dir() for part in RUN_PARTS):
            runs.append(path)
        elif any(path.glob("*.mcap")) or any(path.glob("*.mcap.part")):
            logs.append(path)  # read as one log; a folder mixing plants is refused by the reader
        else:
            raise LfblError(
                f"{path} is neither a run folder (it has none of {', '.join(p + '/' for p in RUN_PARTS)}), "
                "a sweep folder (no sweep.toml) nor a folder of .mcap logs"
            )
    return sweeps, runs, logs


def _report(args: argparse.Namespace) -> None:
    from collectors.collection.tasks import load_tasks

    sweeps, runs, logs = _kinds(args.paths)
    tasks = load_tasks(args.tasks)  # a bad task file is refused before any report is written
    if tasks and not runs:
        raise LfblError("--task replays controllers of a run folder: give one (RUN with logs/ and learn/)")
    for folder in sweeps:
        _sweep_report(folder)
    for folder in runs:
        _run_report(folder, tasks)
    results = {}
    for i, path in enumerate(logs):
        if i and not args.json:
            print()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            log = read_log(path, cache_dir=args.cache)
        for warning in caught:  # on stderr, so that --json's stdout stays JSON
            print(f"lfbl-report: warning: {warning.message}", file=sys.stderr)
        results[str(path)] = summarize(log)
        if not args.json:
            print(format_summary(path, results[str(path)]))
    if args.json:
        print(json.dumps(json_safe(results), indent=2, allow_nan=False))  # NaN is not JSON: null


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return run_command("lfbl-report", lambda: _report(args))


if __name__ == "__main__":
    raise SystemExit(main())
