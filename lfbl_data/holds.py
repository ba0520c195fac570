"""Per-hold quantities of held-command logs (CarRacing's E2 protocol), as pure functions of frames."""

from __future__ import annotations

import polars as pl


def hold_samples(steps: pl.DataFrame, episodes: pl.DataFrame, hold_steps: int, dt: float) -> pl.DataFrame:
    """One row per complete hold: ``episode, hold``, the held ``command.*``, ``speed`` (V at the
    hold's first step), ``accel`` = (V after the hold − V at its start) / (hold_steps·dt), the mean
    speed difference per second over the hold, ``on_road`` (the least fraction of wheels on the
    road during the hold) and ``held`` (gas and brake the same over the whole hold: every hold of a
    hold-random log, only the random pedal holds of a stack log). V after the hold is the next hold's
    first V, or the episode's final V."""
    held = (pl.col("command.gas").n_unique() == 1) & (pl.col("command.brake").n_unique() == 1)
    finals = episodes.select("episode", pl.col("steps").alias("step"), pl.col("final.x.V").alias("x.V"))
    speeds = pl.concat([steps.select("episode", "step", "x.V"), finals]).sort("episode", "step")
    speeds = speeds.with_columns((pl.col("step") // hold_steps).alias("hold"))
    starts = speeds.filter(pl.col("step") % hold_steps == 0)
    after = starts.select("episode", (pl.col("hold") - 1).alias("hold"), pl.col("x.V").alias("speed_after"))
    per_hold = (
        steps.with_columns((pl.col("step") // hold_steps).alias("hold"))
        .group_by("episode", "hold", maintain_order=True)
        .agg(
            pl.len().alias("steps"),
            pl.col("x.V").first().alias("speed"),
            pl.col("command.steer").first(),
            pl.col("command.gas").first(),
            pl.col("command.brake").first(),
            pl.col("extra.on_road").min().alias("on_road"),
            held.alias("held"),
        )
    )
    return (
        per_hold.join(after, on=["episode", "hold"], how="inner")
        .filter(pl.col("steps") == hold_steps)
        .with_columns(((pl.col("speed_after") - pl.col("speed")) / (hold_steps * dt)).alias("accel"))
        .drop("steps", "speed_after")
        .sort("episode", "hold")
    )


def with_hold_acceleration(
    steps: pl.DataFrame, episodes: pl.DataFrame, hold_steps: int, dt: float
) -> pl.DataFrame:
    """``steps`` with the columns ``hold`` and ``hold_accel`` (null on an incomplete hold)."""
    samples = hold_samples(steps, episodes, hold_steps, dt).select(
        "episode", "hold", pl.col("accel").alias("hold_accel")
    )
    return steps.with_columns((pl.col("step") // hold_steps).alias("hold")).join(
        samples, on=["episode", "hold"], how="left", maintain_order="left"
    )
