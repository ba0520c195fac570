"""A racing line inside the road: the closed line that bends least.

Each centreline point c_i moves along its normal n_i by an offset e_i, |e_i| ≤ half width − margin, and
the line p_i = c_i + e_i·n_i minimizes Σ‖p_{i−1} − 2p_i + p_{i+1}‖². With points about d apart that is
Σ κ_i² d_i⁴: small where the line bends less and where its points lie closer together (the inside of a
bend), so it trades curvature against length: it cuts each bend's apex, and the speed profile on it
laps faster than on the centreline (measured in docs/experiments.md). A convex QP in e, solved
once per track with cvxpy and Clarabel.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np


def normals(points: np.ndarray) -> np.ndarray:
    """Unit left normals of a closed polyline, from the central difference at each point."""
    tangent = np.roll(points, -1, axis=0) - np.roll(points, 1, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def racing_line(centerline: np.ndarray, half_width: float) -> np.ndarray:
    """The closed line of least squared second difference with every point within ``half_width`` of
    its centreline point along the normal (``half_width`` ≤ 0 gives the centreline). It starts on the
    centreline, where CarRacing places the car, so the first steps ask for no sideways jump."""
    points = np.asarray(centerline, dtype=float)
    if half_width <= 0:
        return points.copy()
    normal = normals(points)
    offset = cp.Variable(len(points))
    second = _second_difference(len(points))
    bend = sum(
        cp.sum_squares(second @ (points[:, axis] + cp.multiply(offset, normal[:, axis]))) for axis in (0, 1)
    )
    problem = cp.Problem(cp.Minimize(bend), [cp.abs(offset) <= half_width, offset[0] == 0])
    problem.solve(solver=cp.CLARABEL)
    if offset.value is None:  # Clarabel fails only on degenerate input: fall back to the centreline
        return points.copy()
    return points + offset.value[:, None] * normal


def _second_difference(n: int) -> np.ndarray:
    """The (n, n) matrix taking a closed sequence to its second differences x_{i−1} − 2x_i + x_{i+1}."""
    eye = np.eye(n)
    return np.roll(eye, -1, axis=1) - 2.0 * eye + np.roll(eye, 1, axis=1)
