"""The run report's text (report.md): the E1 table, each task's returns, the seed spread and the
offline scores against the closed loop, from the metrics the report computed."""

from __future__ import annotations

import numpy as np

from analysis.carracing_markdown import carracing_markdown
from analysis.drive_scores import offline_markdown
from analysis.recorded_report import recorded_markdown
from learners.evaluate import (
    gap_closed,
)

POLICIES = {"planner": "open loop", "tracked": "tracked"}
"""How each replay follows E1's plan: open loop (the paper's way) and through the CARE tracker."""


def _offline_markdown(m: dict) -> list[str]:
    if "offline" not in m:
        return []
    outcomes = {n: f"{r:.2f}" for n, r in m["offline"]["outcomes"].items()}
    lines = offline_markdown(m["offline"], outcomes, "## Offline scores against the closed loop")
    note = (
        "These scores use the logged next states, as on a recorded car (no simulator), so the one-step "
        "loss differs from the E1 table's held-out loss, which replays the simulated plant from each "
        "held-out state with the controller's own input."
    )
    return [*lines, note, "", "![offline_scores](offline_scores.png)", ""]


def _heldout_gap(r: dict) -> str:
    gap = r["gap_closed"]["heldout_loss"]
    return "n/a" if gap is None else f"{100 * gap:.1f} %"


def gaps_closed(r: dict, nominal: dict, oracle: dict) -> dict[str, float]:
    """The nominal → oracle gap a controller closes, on the held-out loss and on each E1 return."""
    gaps = {"heldout_loss": gap_closed(r["heldout_loss"], nominal["heldout_loss"], oracle["heldout_loss"])}
    for p in POLICIES:
        key = f"e1_{p}"
        gaps[f"{key}_return"] = gap_closed(
            r[key]["tracking_return"], nominal[key]["tracking_return"], oracle[key]["tracking_return"]
        )
    return gaps


def _percent(value: float | None) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{100 * value:.1f} %"


def _tasks_markdown(tasks: dict) -> list[str]:
    """One table per ``--task``: every controller's returns and the gaps it closes."""
    lines: list[str] = []
    for task, results in tasks.items():
        lines += [
            f"## Task `{task}`: the same controllers on a task of the user's (`--task`)",
            "",
            "| controller | open-loop return | final error [m] | tracked return | gap closed (open loop) "
            "| gap closed (tracked) |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for name, r in results.items():
            planner = r["planner"]
            lines.append(
                f"| {name} | {planner['tracking_return']:.2f} | {planner['final_position_error']:.4f} | "
                f"{r['tracked']['tracking_return']:.2f} | {_percent(r['gap_closed']['planner'])} | "
                f"{_percent(r['gap_closed']['tracked'])} |"
            )
        lines += ["", f"![task {task}](task_{task}.png)", ""]
    return lines


def _spread_markdown(spread: dict) -> list[str]:
    """The seed spread of each learner kind run with several seeds, on every task."""
    if not spread:
        return []
    lines = [
        "## Seed spread: open-loop gap closed over seeds, per task",
        "",
        "| task | learner | seeds | mean | std | min | max |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for task, kinds in spread.items():
        for kind, s in kinds.items():
            lines.append(
                f"| {task} | {kind} | {len(s['gap_closed'])} | {_percent(s['mean'])} | {_percent(s['std'])} "
                f"| {_percent(s['min'])} | {_percent(s['max'])} |"
            )
    return [*lines, "", "![seed_spread](seed_spread.png)", ""]


def report_markdown(m: dict) -> str:
    lines = [f"# lfbl report: {m['run']}", ""]
    if m["missing"] or m["warnings"]:
        lines += ["## Missing or damaged", ""] + [f"- {x}" for x in m["missing"] + m["warnings"]] + [""]
    if "controllers" in m:
        lines += [
            f"## E1: nominal, learned and oracle controllers (training log `{m['training_log']}`)",
            "",
            "| controller | held-out LFBL loss | E1 open-loop return | final error [m] | E1 tracked return "
            "| gap closed (open loop) | gap closed (held-out loss) |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for name, r in m["controllers"].items():
            lines.append(
                f"| {name} | {r['heldout_loss']:.3e} | {r['e1_planner']['tracking_return']:.2f} | "
                f"{r['e1_planner']['final_position_error']:.4f} | {r['e1_tracked']['tracking_return']:.2f} | "
                f"{100 * r['gap_closed']['e1_planner_return']:.1f} % | {_heldout_gap(r)} |"
            )
        scored = m["controllers"]["nominal"]["heldout_scored"]
        note = m["controllers"]["nominal"].get("heldout_gap_note", "")
        lines += [
            "",
            f"Held-out loss: on the {scored['episodes']} episodes ({scored['steps']:,} steps) that every "
            f"learner held out ({', '.join(map(str, scored['list']))}), the same steps for every row. "
            "Return: −Σ‖ξ_k − ξ_ref,k‖ over the episode. Gap closed: (controller − nominal) / (oracle − "
            "nominal); above 100 % beats the oracle (which still carries the zero-order-hold error)."
            + (f" Held-out gap closed {note}." if note else ""),
            "",
        ]
    lines += _tasks_markdown(m.get("tasks", {})) + _offline_markdown(m)
    lines += _spread_markdown(m.get("seed_spread", {}))
    for name, p in m.get("preprocess", {}).items():
        lines += [
            f"## Preprocessing net `{name}` (CarRacing)",
            "",
            f"Held-out pedal RMSE {p['heldout_rmse']:.4f} on {p['heldout_holds']} holds (best constant "
            f"predictor {p['constant_mse'] ** 0.5:.4f}); closed-loop acceleration tracking RMSE "
            f"{p['tracking_rmse']:.2f} units/s² on a straight.",
            "",
        ]
    if "carracing" in m:
        lines += carracing_markdown(m["carracing"], m.get("carracing_offline"))
    if "recorded" in m:
        lines += recorded_markdown(m["recorded"])
    for key, name in m["figures"].items():
        if not key.startswith(("carracing_", "recorded_", "task_", "seed_spread", "offline_scores")):
            lines += [f"![{key}]({name})", ""]
    if m["logs"]:
        lines += [
            "## Logs",
            "",
            "| log | episodes | steps | mean LFBL loss | clipped |",
            "| --- | --- | --- | --- | --- |",
        ]
        for name, s in m["logs"].items():
            lines.append(
                f"| {name} | {s['episodes']} | {s['steps']:,} | {s['loss_mean']:.3e} | "
                f"{100 * s['clipped_fraction']:.2f} % |"
            )
    return "\n".join(lines) + "\n"
