"""The CarRacing section's text: each controller's drive (laps, score, gap to the limit lap and where
it is lost), its offline scores beside it, and each correction against the nominal."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import numpy as np

from analysis.carracing_report import PHASES, STUCK_SPEED, STUCK_STEPS
from analysis.drive_scores import offline_markdown


def _seconds(value: float | None, sign: str = "") -> str:
    return "—" if value is None else f"{value:{sign}.2f}"


def _drive_cell(m: dict) -> str:
    return f"{m['mean_score']:.1f} ({m['laps_completed']}/{m['episodes']} laps, {m['recoveries']} rec.)"


def carracing_markdown(metrics: dict, offline: dict | None = None) -> list[str]:
    lines = [
        "## E3: CarRacing evaluation tracks",
        "",
        "Off-track moments, three ways: all four wheels off the road / any wheel off / the car's centre "
        f"outside the road's half width. Stuck: under {STUCK_SPEED:g} units/s for {STUCK_STEPS} steps. "
        "Recoveries: the stack's spin recoveries (`stack.spin_slip`).",
        "",
        "Gap to the limit: the lap time minus the lap the stack's limits allow on that track (its speed "
        "profile on its line from a standing start; the limits and line of the first stack drive in this "
        "table, for every row). The friction circle's lap is tighter: on the same line, speeding up and "
        "braking in a bend take from its cornering grip (√(1 − (V²κ/lateral)²) of the limit is left), "
        "which the stack's passes do not plan with; its gap is what better tracking can still buy.",
        "",
        "| controller | mean ± std score | min | laps | mean lap [s] | gap to the limit [s] "
        "| gap to the friction circle [s] | off: all / any / centre | stuck | recoveries "
        "| mean LFBL loss per step |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, m in metrics.items():
        loss = f"{m['mean_step_loss']:.3e}" if np.isfinite(m["mean_step_loss"]) else "— (not linearized)"
        lines.append(
            f"| {name} | {m['mean_score']:.1f} ± {m['std_score']:.1f} | {m['min_score']:.1f} "
            f"| {m['laps_completed']}/{m['episodes']} | {_seconds(m['mean_lap_time'])} "
            f"| {_seconds(m['mean_gap_to_limit'], '+')} | {_seconds(m['mean_gap_to_circle'], '+')} "
            f"| {m['off_track']} / {m['wheel_off']} / "
            f"{m['centre_off']} | {m['stuck']} | {m['recoveries']} | {loss} |"
        )
    lines += phase_table(metrics)
    lines += [
        "",
        "| controller | track seed | score | tiles | lap | lap time [s] | limit lap [s] | gap [s] "
        "| friction-circle lap [s] | gap [s] | off: all / any / centre | stuck | recoveries |",
        "|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, m in metrics.items():
        for r in m["per_track"]:
            lines.append(
                f"| {name} | {r['track_seed']} | {r['score']:.1f} | {r['tiles_visited']}/{r['track_tiles']} "
                f"| {'yes' if r['lap_completed'] else 'no'} | {_seconds(r['lap_time'])} "
                f"| {_seconds(r.get('limit_lap'))} | {_seconds(r.get('gap_to_limit'), '+')} "
                f"| {_seconds(r.get('circle_lap'))} | {_seconds(r.get('gap_to_circle'), '+')} "
                f"| {r['off_track']} / {r['wheel_off']} / {r['centre_off']} | {r['stuck']} "
                f"| {r['recoveries']} |"
            )
    lines += versus_nominal(metrics)
    lines += offline_markdown(offline or {}, {name: _drive_cell(m) for name, m in metrics.items()})
    shown = ("tracks", "speed", "loss", *(("scores",) if offline else ()))
    figures = [f"![{name}](carracing_{name}.png)" for name in shown]
    return [*lines, *(line for figure in figures for line in ("", figure)), ""]


def phase_table(metrics: dict) -> list[str]:
    """Where each controller's gap to the limit is, by the limit lap's phase (none without limits)."""
    rows = [(name, m["mean_lost"]) for name, m in metrics.items() if m["mean_lost"]["cornering"] is not None]
    if not rows:
        return []
    lines = [
        "",
        "Where the gap to the limit is: each completed lap's time over the limit lap's segments minus the "
        "limit lap's, summed by the limit lap's phase there (its profile rising or at the top speed, "
        "falling, or at the cornering grip), mean over completed laps [s]. They add up to a little more "
        "than the gap: CarRacing ends a lap at its last tile, a few units before the line's first point, "
        "and the gap credits the car with the limit lap's time over that stretch:",
        "",
        "| controller | speeding up | braking | cornering |",
        "|---|---:|---:|---:|",
    ]
    for name, lost in rows:
        lines.append("| " + " | ".join([name, *(_seconds(lost[phase], "+") for phase in PHASES)]) + " |")
    return lines


def _gap_closed(rows: list[tuple[dict, dict]]) -> str:
    """The mean change of lap time over tracks both lapped, and the share of the nominal's gap to the
    friction circle it closed there (how much of what better tracking can buy it bought)."""
    both = [(r, b) for r, b in rows if r["lap_time"] is not None and b["lap_time"] is not None]
    if not both:
        return "—"
    change = float(np.mean([r["lap_time"] - b["lap_time"] for r, b in both]))
    gap = [b.get("gap_to_circle") for _, b in both]
    if any(g is None for g in gap) or np.mean(gap) <= 0:
        return f"{change:+.3f}"
    return f"{change:+.3f} ({-change / float(np.mean(gap)):.0%} of the nominal's gap to the friction circle)"


POINTS_PER_SECOND = 5.0
"""What a second of lap costs in CarRacing's score: 0.1 a frame at 50 frames a second."""


def _ceiling(nominal: dict) -> str:
    """The most a correction can gain on the stack's line, in points: the nominal's gap to the friction
    circle (empty without it)."""
    gap = nominal["mean_gap_to_circle"]
    if gap is None:
        return ""
    return (
        f" The nominal laps {gap:.2f} s from the friction circle here: a correction that drove the stack's "
        f"line at the tyres' limit would gain about {POINTS_PER_SECOND * gap:+.1f} points "
        f"({POINTS_PER_SECOND:g} a second of lap), the most better tracking can buy on this line."
    )


def versus_nominal(metrics: dict) -> list[str]:
    """What each other stack controller changed against the nominal stack, track by track: score and
    lap time, mean and corner speed, the share of steps braking (none without a nominal drive)."""
    if "nominal" not in metrics:
        return []
    base = {r["track_seed"]: r for r in metrics["nominal"]["per_track"]}
    lines = [
        "",
        "Against the nominal stack, per track (corner speed: the slowest tenth of the steps' speeds; "
        "braking: the share of steps with the brake on, nominal → this controller)."
        + _ceiling(metrics["nominal"]),
        "",
        "| controller | track seed | Δ score | Δ lap time [s] | Δ mean speed [units/s] "
        "| Δ corner speed [units/s] | braking |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, m in metrics.items():
        if name == "nominal" or not np.isfinite(m["mean_step_loss"]):
            continue  # the nominal itself, and drivers that do not linearize (pursuit)
        rows = [(r, base[r["track_seed"]]) for r in m["per_track"] if r["track_seed"] in base]
        for r, b in rows:
            lap = None if r["lap_time"] is None or b["lap_time"] is None else r["lap_time"] - b["lap_time"]
            lines.append(
                f"| {name} | {r['track_seed']} | {r['score'] - b['score']:+.1f} | {_seconds(lap, '+')} "
                f"| {r['mean_speed'] - b['mean_speed']:+.1f} | {r['corner_speed'] - b['corner_speed']:+.1f} "
                f"| {b['braking_share']:.0%} → {r['braking_share']:.0%} |"
            )
        gains = [r["score"] - b["score"] for r, b in rows]
        if gains:
            ahead = f"ahead on {sum(g > 0 for g in gains)}/{len(gains)}"
            lines.append(f"| {name}: mean | | {np.mean(gains):+.2f} ({ahead}) | {_gap_closed(rows)} | | | |")
    return lines
