"""``lfbl-report SWEEP_DIR``: a sweep's robustness figure and summary table (from its trials.csv)."""

from __future__ import annotations

from pathlib import Path

import polars as pl

from analysis.figures import robustness_figure
from learners.sweep import format_summary, summary_table
from lfbl_data.files import write_text


def is_sweep(folder: Path) -> bool:
    return (folder / "plan.json").is_file()


def build_sweep_report(folder: Path) -> tuple[Path, str]:
    """Write ``folder/report/robustness.png`` and ``report.md``; return the report's path and its
    summary table (Markdown)."""
    trials_csv = folder / "trials.csv"
    if not trials_csv.is_file():
        raise FileNotFoundError(
            f"{folder} is a sweep that has not finished a pass (no trials.csv): run its lfbl-learn sweep "
            "command again to finish it"
        )
    trials = pl.read_csv(trials_csv, schema_overrides={"reason": pl.String})
    out = folder / "report"
    out.mkdir(exist_ok=True)
    robustness_figure(trials, out / "robustness.png")
    failures = trials.filter(pl.col("status") == "failed")
    stopped = trials.filter(pl.col("status") == "stopped")
    table = format_summary(summary_table(trials))
    lines = [
        f"# Sweep {folder.name}",
        "",
        f"{trials.height} trials, {failures.height} failed, {stopped.height} stopped early (ASHA). Gap "
        "closed = (nominal − learned) / (nominal − oracle) of E1's open-loop tracking return and of the "
        "held-out LFBL loss, over the seeds that finished.",
        "",
        table,
        "",
        "![robustness](robustness.png)",
    ]
    if failures.height:
        lines += ["", "## Failed trials", ""]
        lines += [f"- {r['id']} ({r['setting']}): {r['reason']}" for r in failures.iter_rows(named=True)]
    if stopped.height:
        lines += ["", "## Trials stopped early", ""]
        lines += [f"- {r['id']} ({r['setting']}): {r['reason']}" for r in stopped.iter_rows(named=True)]
    report = out / "report.md"
    write_text(report, "\n".join(lines) + "\n")
    return report, table
