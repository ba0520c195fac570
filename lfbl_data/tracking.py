"""Tracking metrics of planned episodes, from a log's frames (pure functions).

The E1 tracking return is the paper's reward summed over an episode, −Σ_k ‖ξ_k − ξ_ref,k‖₂, over every
state of the episode: the logged steps k = 0 … N−1 and the state after the last step against the
plan's end ξ_ref,N (the ``goal`` of the episode message).
"""

from __future__ import annotations

import numpy as np
import polars as pl

from lfbl_data.linear import xi, xi_from_outputs
from lfbl_data.schema import columns


def tracking_errors(steps: pl.DataFrame) -> np.ndarray:
    """‖ξ_k − ξ_ref,k‖₂ per step (NaN where no plan was followed)."""
    reference = steps.select(columns("xi_ref")).fill_null(float("nan")).to_numpy()
    return np.linalg.norm(xi(steps) - reference, axis=1)


def episode_tracking(steps: pl.DataFrame, episodes: pl.DataFrame) -> pl.DataFrame:
    """Per finished episode that followed a plan: ``episode, tracking_return, final_position_error``
    (‖y_N − goal position‖₂ [m]) and ``final_state_error`` (‖ξ_N − ξ_ref,N‖₂)."""
    planned = episodes.filter(pl.col("goal.p_x").is_not_null())
    final_xi = xi_from_outputs(
        planned.select([f"final.{c}" for c in columns("y")]).to_numpy(),
        planned.select([f"final.{c}" for c in columns("ydot")]).to_numpy(),
    )
    goal = planned.select([f"goal.{f}" for f in ("p_x", "v_x", "p_y", "v_y")]).to_numpy()
    final_error = np.linalg.norm(final_xi - goal, axis=1)
    position_error = np.linalg.norm((final_xi - goal)[:, [0, 2]], axis=1)
    per_step = (
        steps.select("episode", pl.Series("error", tracking_errors(steps)))
        .filter(pl.col("error").is_not_nan())
        .group_by("episode")
        .agg(pl.col("error").sum().alias("step_errors"))
    )
    return (
        pl.DataFrame(
            {
                "episode": planned["episode"],
                "final_state_error": final_error,
                "final_position_error": position_error,
            }
        )
        .join(per_step, on="episode", how="left")
        .select(
            "episode",
            (-(pl.col("step_errors") + pl.col("final_state_error"))).alias("tracking_return"),
            "final_position_error",
            "final_state_error",
        )
        .sort("episode")
    )
