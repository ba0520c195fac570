"""The linear reference model and the discrete LFBL loss. See docs/method.md.

The linearized car is two decoupled double integrators with state ξ = (p_x, ṗ_x, p_y, ṗ_y) and input
v = (ÿ_x, ÿ_y). Discretized exactly with a zero-order hold on v over Δt, ξ⁺ = Ā ξ + B̄ v with, per
axis, Ā = [[1, Δt], [0, 1]] and B̄ = (Δt²/2, Δt). From a log, H_k = ξ_{k+1} − Ā ξ_k is what the plant
did beyond the free motion, and the point-wise loss ℓ_k = ‖B̄ v_k − H_k‖² is zero exactly when the plant
answered v_k like the reference.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from lfbl_data.schema import columns


def continuous_reference() -> tuple[np.ndarray, np.ndarray]:
    """(A′, B′) of ξ̇ = A′ξ + B′v."""
    a = np.zeros((4, 4))
    a[0, 1] = a[2, 3] = 1.0
    b = np.zeros((4, 2))
    b[1, 0] = b[3, 1] = 1.0
    return a, b


def discrete_reference(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Ā, B̄): the exact zero-order-hold discretization of (A′, B′) with step ``dt``."""
    axis_a = np.array([[1.0, dt], [0.0, 1.0]])
    axis_b = np.array([0.5 * dt * dt, dt])
    a = np.zeros((4, 4))
    b = np.zeros((4, 2))
    a[:2, :2] = a[2:, 2:] = axis_a
    b[:2, 0] = b[2:, 1] = axis_b
    return a, b


def xi_from_outputs(y: np.ndarray, ydot: np.ndarray) -> np.ndarray:
    """ξ = (p_x, ṗ_x, p_y, ṗ_y) from y = (p_x, p_y) and ẏ, for arrays of shape (..., 2)."""
    return np.stack([y[..., 0], ydot[..., 0], y[..., 1], ydot[..., 1]], axis=-1)


def xi(steps: pl.DataFrame) -> np.ndarray:
    """ξ_k of every row of a step frame, shape (rows, 4)."""
    return xi_from_outputs(steps.select(columns("y")).to_numpy(), steps.select(columns("ydot")).to_numpy())


def next_values(steps: pl.DataFrame, episodes: pl.DataFrame, names: list[str]) -> np.ndarray:
    """Columns ``names`` (of x, y or ẏ) one step later, per row: from the next row of the same
    episode, or from the episode's final state after its last step. NaN where neither is in the log
    (the cut end of a partial episode)."""
    final = episodes.select(
        "episode",
        (pl.col("steps") - 1).alias("step"),
        *[pl.col(f"final.{c}").alias(f"next.{c}") for c in names],
    )
    follows = pl.col("step").shift(-1).over("episode") == pl.col("step") + 1
    shifted = steps.select(
        "episode",
        "step",
        *[pl.when(follows).then(pl.col(c).shift(-1).over("episode")).alias(f"next.{c}") for c in names],
    )
    merged = shifted.join(final, on=["episode", "step"], how="left", maintain_order="left", suffix="_final")
    return (
        merged.select(*[pl.coalesce(f"next.{c}", f"next.{c}_final").alias(c) for c in names])
        .fill_null(float("nan"))
        .to_numpy()
    )


def next_xi(steps: pl.DataFrame, episodes: pl.DataFrame) -> np.ndarray:
    """ξ_{k+1} of every row (see :func:`next_values`)."""
    values = next_values(steps, episodes, [*columns("y"), *columns("ydot")])
    return xi_from_outputs(values[:, :2], values[:, 2:])


def step_residual(v: np.ndarray, xi_now: np.ndarray, xi_next: np.ndarray, dt: float) -> np.ndarray:
    """B̄ v − H with H = ξ_{k+1} − Ā ξ_k, for arrays (..., 2), (..., 4), (..., 4): how the plant's
    step differed from the linear reference's. The one place the LFBL residual is computed."""
    a_bar, b_bar = discrete_reference(dt)
    return v @ b_bar.T - (xi_next - xi_now @ a_bar.T)


def step_loss(v: np.ndarray, xi_now: np.ndarray, xi_next: np.ndarray, dt: float) -> np.ndarray:
    """The point-wise discrete LFBL loss ℓ = ‖B̄ v − H‖² (see :func:`step_residual`)."""
    return np.sum(step_residual(v, xi_now, xi_next, dt) ** 2, axis=-1)


def residual(steps: pl.DataFrame, episodes: pl.DataFrame, dt: float) -> np.ndarray:
    """B̄ v_k − H_k per logged row, shape (rows, 4)."""
    return step_residual(steps.select(columns("v")).to_numpy(), xi(steps), next_xi(steps, episodes), dt)


def lfbl_loss(steps: pl.DataFrame, episodes: pl.DataFrame, dt: float) -> np.ndarray:
    """The point-wise discrete LFBL loss ℓ_k = ‖B̄ v_k − H_k‖² per row (NaN where ξ_{k+1} is unknown)."""
    return np.sum(residual(steps, episodes, dt) ** 2, axis=1)


def scaled_lstsq(design: np.ndarray, target: np.ndarray, ridge: float = 0.0) -> np.ndarray:
    """argmin_w ‖design·w − target‖² + ridge·‖w‖², solved on unit-norm columns.

    Regressors differ in scale by orders of magnitude (1/V against V, pedal against speed²), so the
    columns are normalized before solving and the weights scaled back. A zero column gets weight 0.
    """
    scale = np.linalg.norm(design, axis=0)
    scale[scale == 0] = 1.0
    scaled = design / scale
    if ridge > 0:
        weights = np.linalg.solve(scaled.T @ scaled + ridge * np.diag(1.0 / scale**2), scaled.T @ target)
    else:
        weights = np.linalg.lstsq(scaled, target, rcond=None)[0]
    return (weights.T / scale).T
