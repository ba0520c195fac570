"""A racing line inside the road: the closed line that bends least.

Each centreline point c_i moves along its normal n_i by an offset e_i, |e_i| ≤ half width − margin, and
the line p_i = c_i + e_i·n_i minimizes Σ‖p_{i−1} − 2p_i + p_{i+1}‖². With points about d apart that is
Σ κ_i² d_i⁴: small where the line bends less and where its points lie closer together (the inside of a
bend), so it trades curvature against length: it cuts each bend's apex, and the speed profile on it
laps faster than on the centreline (measured in docs/experiments/racing-at-the-limit.md). A convex
QP in e, solved once per track with Clarabel (as the planner is, without a modelling layer).
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp


def normals(points: np.ndarray) -> np.ndarray:
    """Unit left normals of a closed polyline, from the central difference at each point."""
    tangent = np.roll(points, -1, axis=0) - np.roll(points, 1, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def second_difference(n: int) -> sp.csr_matrix:
    """The (n, n) matrix taking a closed sequence to its second differences x_{i−1} − 2x_i + x_{i+1}."""
    eye = sp.identity(n, format="csr")
    ring = sp.csr_matrix((np.ones(n), (np.arange(n), (np.arange(n) + 1) % n)), shape=(n, n))
    return ring + ring.T - 2.0 * eye


def racing_line(centerline: np.ndarray, half_width: float) -> np.ndarray:
    """The closed line of least squared second difference with every point within ``half_width`` of
    its centreline point along the normal (``half_width`` ≤ 0 gives the centreline). It starts on the
    centreline, where CarRacing places the car, so the first steps ask for no sideways jump."""
    points = np.asarray(centerline, dtype=float)
    if half_width <= 0:
        return points.copy()
    n = len(points)
    normal = normals(points)
    second = second_difference(n)
    # Σ_axis ‖D (c_a + diag(n_a) e)‖² = eᵀ P e + 2 qᵀ e + const; Clarabel minimizes ½ eᵀ(2P)e + (2q)ᵀe.
    p = sum(sp.diags(normal[:, a]) @ second.T @ second @ sp.diags(normal[:, a]) for a in (0, 1))
    q = sum(normal[:, a] * (second.T @ (second @ points[:, a])) for a in (0, 1))
    eye = sp.identity(n, format="csc")
    start = sp.csc_matrix((np.ones(1), ([0], [0])), shape=(1, n))
    a = sp.vstack([start, eye, -eye], format="csc")  # e_0 = 0; e ≤ h and −e ≤ h
    b = np.concatenate([[0.0], np.full(2 * n, half_width)])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    cones = [clarabel.ZeroConeT(1), clarabel.NonnegativeConeT(2 * n)]
    solution = clarabel.DefaultSolver(sp.triu(2.0 * p, format="csc"), 2.0 * q, a, b, cones, settings).solve()
    if str(solution.status) not in ("Solved", "AlmostSolved"):  # degenerate input: keep the centreline
        return points.copy()
    offset = np.clip(np.asarray(solution.x), -half_width, half_width)
    return points + offset[:, None] * normal
