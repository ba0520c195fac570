"""A summary of one log: what was recorded and how far the plant was from the linear reference."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from lfbl_data import Log, lfbl_loss
from lfbl_data.tracking import episode_tracking


def summarize(log: Log) -> dict:
    """Counts, flags and the discrete LFBL loss of a log, as plain numbers (stable keys)."""
    steps = log.steps
    loss = lfbl_loss(steps, log.episodes, log.dt)
    known = loss[np.isfinite(loss)]
    per_episode = (
        steps.with_columns(pl.Series("loss", loss))
        .filter(pl.col("loss").is_not_nan())
        .group_by("episode")
        .agg(pl.col("loss").mean())
    )["loss"].to_numpy()
    run = log.run
    tracking = episode_tracking(steps, log.episodes)
    return {
        "plant_kind": run.plant_kind,
        "plant": run.plant or {},
        "source": run.extra.get("source", ""),
        "model": run.model,
        "dt": log.dt,
        "complete_file": log.salvage.complete,
        "episodes": int(log.episodes.height),
        "partial_episodes": len(log.salvage.partial_episodes),
        "steps": int(steps.height),
        "terminated": int(log.episodes["terminated"].sum()),
        "truncated": int(log.episodes["truncated"].sum()),
        "clipped_fraction": float(steps["clipped"].mean() or 0.0),
        "speed_guard_fraction": float(steps["speed_guard"].mean() or 0.0),
        "loss_mean": float(known.mean()) if known.size else float("nan"),
        "loss_median": float(np.median(known)) if known.size else float("nan"),
        "loss_p95": float(np.percentile(known, 95)) if known.size else float("nan"),
        "episode_loss_min": float(per_episode.min()) if per_episode.size else float("nan"),
        "episode_loss_max": float(per_episode.max()) if per_episode.size else float("nan"),
        "policy": run.policy or "unknown",
        "planned_episodes": int(tracking.height),
        "tracking_return_mean": float(tracking["tracking_return"].mean()) if tracking.height else None,
        "final_position_error_mean": float(tracking["final_position_error"].mean())
        if tracking.height
        else None,
    }


def format_summary(path: Path, s: dict) -> str:
    carracing = s["plant_kind"] == "carracing"
    params = ", ".join(f"{k}={v:g}" for k, v in s["plant"].items())
    if carracing or s["plant_kind"] == "recorded":  # no parameters: the Box2D car, a real car
        model = ", ".join(f"{k}={v:g}" for k, v in s["model"].items())
        what = "carracing (Box2D)" if carracing else f"recorded, imported from {s.get('source') or '?'}"
        plant_lines = [f"plant     {what}", f"model     {model or '—'}"]
    else:
        model = ", ".join(f"{k}={v:g}" for k, v in s["model"].items() if s["plant"].get(k) != v)
        plant_lines = [
            f"plant     {s['plant_kind']}: {params}",
            f"model     differs in: {model or 'nothing (model = plant)'}",
        ]
    ended = "completed the lap or left the playfield" if carracing else "left the bounds"
    if s["plant_kind"] == "recorded":
        episodes = f"episodes  {s['episodes']} cut from the recording, {s['partial_episodes']} partial"
    else:
        episodes = (
            f"episodes  {s['episodes']} finished ({s['truncated']} ran to the time limit, "
            f"{s['terminated']} {ended}), {s['partial_episodes']} partial"
        )
    lines = [
        f"log       {path}" + ("" if s["complete_file"] else "  (cut short: salvaged)"),
        *plant_lines,
        episodes,
        f"steps     {s['steps']:,} at dt = {s['dt']:g} s; clipped {100 * s['clipped_fraction']:.2f} %, "
        f"speed guard {100 * s['speed_guard_fraction']:.2f} %",
        f"LFBL loss per step ‖B̄v − H‖²: mean {s['loss_mean']:.3e}, median {s['loss_median']:.3e}, "
        f"95th percentile {s['loss_p95']:.3e}",
        f"          per-episode mean from {s['episode_loss_min']:.3e} to {s['episode_loss_max']:.3e}",
    ]
    if s["planned_episodes"]:
        lines.append(
            f"tracking  policy {s['policy']}, {s['planned_episodes']} planned episode(s): return "
            f"−Σ‖ξ − ξ_ref‖ = {s['tracking_return_mean']:.2f}, final position error "
            f"{s['final_position_error_mean']:.4f} {'units' if carracing else 'm'} (means)"
        )
    return "\n".join(lines)
