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


def episode_return(
    xi_steps: np.ndarray, xi_ref: np.ndarray, xi_final: np.ndarray, goal: np.ndarray
) -> tuple[float, float, float]:
    """One episode's (tracking return, final position error [m], final state error).

    Args:
        xi_steps: ξ_k of the logged steps, shape (N, 4); xi_ref: ξ_ref,k, shape (N, 4);
        xi_final: ξ_N after the last step; goal: ξ_ref,N, the plan's end.
    """
    end = np.asarray(xi_final) - np.asarray(goal)
    step_errors = np.linalg.norm(np.asarray(xi_steps) - np.asarray(xi_ref), axis=1).sum()
    return (
        float(-(step_errors + np.linalg.norm(end))),
        float(np.linalg.norm(end[[0, 2]])),
        float(np.linalg.norm(end)),
    )


def episode_tracking(steps: pl.DataFrame, episodes: pl.DataFrame) -> pl.DataFrame:
    """Per finished episode that followed a plan: ``episode, tracking_return, final_position_error``
    (‖y_N − goal position‖₂ [m]) and ``final_state_error`` (‖ξ_N − ξ_ref,N‖₂), by :func:`episode_return`."""
    planned = episodes.filter(pl.col("goal.p_x").is_not_null())
    names = ("episode", "tracking_return", "final_position_error", "final_state_error")
    if planned.height == 0:
        return pl.DataFrame(schema={n: pl.Int64 if n == "episode" else pl.Float64 for n in names})
    final_xi = xi_from_outputs(
        planned.select([f"final.{c}" for c in columns("y")]).to_numpy(),
        planned.select([f"final.{c}" for c in columns("ydot")]).to_numpy(),
    )
    goals = planned.select([f"goal.{f}" for f in ("p_x", "v_x", "p_y", "v_y")]).to_numpy()
    by_episode = steps.filter(pl.col("episode").is_in(planned["episode"].implode())).partition_by(
        "episode", as_dict=True
    )
    rows = []
    for episode, xi_final, goal in zip(planned["episode"], final_xi, goals, strict=True):
        own = by_episode[(episode,)]
        rows.append(
            (episode, *episode_return(xi(own), own.select(columns("xi_ref")).to_numpy(), xi_final, goal))
        )
    return pl.DataFrame(rows, schema=list(names), orient="row").sort("episode")
