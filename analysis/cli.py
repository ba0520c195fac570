"""``lfbl-report``: a run folder's report (figures, metrics.json, report.md), or log summaries."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

from analysis.summary import format_summary, summarize
from lfbl_data import read_log
from lfbl_data.cli import run_command


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
    return parser


def _run_report(run: Path) -> None:
    from analysis.report import build_report

    print(f"lfbl-report: replaying controllers and drawing figures for {run} ...", flush=True)
    report = build_report(run)
    metrics = json.loads((report.parent / "metrics.json").read_text())
    for line in metrics["missing"] + metrics["warnings"]:
        print(f"lfbl-report: missing: {line}")
    for name, r in metrics.get("controllers", {}).items():
        closed = 100 * r["gap_closed"]["e1_planner_return"]
        print(
            f"  {name:<16} held-out loss {r['heldout_loss']:.3e}   E1 open-loop return "
            f"{r['e1_planner']['tracking_return']:9.2f}   gap closed {closed:6.1f} %"
        )
    for name, r in metrics.get("carracing", {}).items():
        print(
            f"  CarRacing {name:<12} mean score {r['mean_score']:6.1f} on {r['episodes']} tracks, laps "
            f"{r['laps_completed']}/{r['episodes']}, off-track {r['off_track']}, mean LFBL loss per step "
            f"{r['mean_step_loss']:.3e}"
        )
    print(f"report: {report} (figures and metrics.json beside it)")


def _sweep_report(folder: Path) -> None:
    from analysis.sweep_report import build_sweep_report

    report, table = build_sweep_report(folder)
    print(table)
    print(f"report: {report} (robustness.png beside it)")


def _report(args: argparse.Namespace) -> None:
    from analysis.sweep_report import is_sweep

    for folder in (p for p in args.paths if p.is_dir()):
        _sweep_report(folder) if is_sweep(folder) else _run_report(folder)
    results = {}
    for i, path in enumerate(p for p in args.paths if not p.is_dir()):
        if i and not args.json:
            print()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            log = read_log(path, cache_dir=args.cache)
        for warning in caught:
            print(f"lfbl-report: warning: {warning.message}")
        results[str(path)] = summarize(log)
        if not args.json:
            print(format_summary(path, results[str(path)]))
    if args.json:
        print(json.dumps(results, indent=2))


def main() -> int:
    args = _parser().parse_args()
    return run_command("lfbl-report", lambda: _report(args))


if __name__ == "__main__":
    raise SystemExit(main())
