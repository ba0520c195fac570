"""lfbl_data.linear: the column-scaled least squares both fitters share."""

from __future__ import annotations

import numpy as np
from numpy.testing import assert_allclose

from lfbl_data.linear import scaled_lstsq


def _badly_scaled(rng: np.random.Generator) -> np.ndarray:
    # columns as far apart as 1/V and V² are in the fits: 1e-3 … 1e4
    return rng.normal(size=(200, 4)) * np.array([1e-3, 1.0, 1e2, 1e4])


def test_recovers_exact_weights_of_badly_scaled_columns():
    rng = np.random.default_rng(0)
    design = _badly_scaled(rng)
    weights = np.array([[3.0, -1.0], [0.5, 2.0], [-0.02, 0.1], [1e-4, -3e-4]])
    assert_allclose(scaled_lstsq(design, design @ weights), weights, rtol=1e-9)
    assert_allclose(scaled_lstsq(design, design @ weights[:, 0]), weights[:, 0], rtol=1e-9)


def test_ridge_matches_the_closed_form_and_a_zero_column_gets_zero_weight():
    rng = np.random.default_rng(1)
    design = np.c_[_badly_scaled(rng), np.zeros(200)]
    target = rng.normal(size=200)
    ridge = 0.3
    closed_form = np.linalg.solve(design.T @ design + ridge * np.eye(5), design.T @ target)
    assert_allclose(scaled_lstsq(design, target, ridge), closed_form, rtol=1e-7, atol=1e-12)
    assert scaled_lstsq(design, target)[-1] == 0.0
