"""Scoring a correction on a log whose plant is not simulated here (a recorded car, CarRacing).

Without a simulator no controller can be replayed, but each logged step still says what the plant did
for the input it got: H_k = ξ_{k+1} − Ā ξ_k for u_k. A controller c claims that u_k is what it would
send for the virtual input v_c,k that solves c(x_k, v) = u_k; if c linearized the plant exactly, the
plant would then have answered like the reference, B̄ v_c,k = H_k. So

- the held-out one-step LFBL loss of c is ℓ_c,k = ‖B̄ v_c,k − H_k‖² (for the nominal controller
  v_c,k is the logged v_k, so ℓ is the logged loss), and
- its k-step open-loop prediction error is how far the double integrator driven by v_c,j from the
  logged ξ_s ends from the logged position k steps later.

Both are measured on held-out episodes only, and both need no oracle.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from collectors.control.controller import LinearizingController
from collectors.control.features import correction_state
from lfbl_data.linear import discrete_reference, next_xi, step_loss, xi
from lfbl_data.schema import columns


def affine_terms(controller: LinearizingController, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(c(x, 0), ∂c/∂v) of a controller u = c(x, v): its β and α as it acts (exact for a structured
    correction; a residual Δu(x, v) contributes its value and slopes at v = 0)."""
    zero = np.zeros((len(x), 2))
    offset = controller(x, zero).u_cmd
    slopes = [controller(x, np.broadcast_to(e, zero.shape)).u_cmd - offset for e in np.eye(2)]
    return offset, np.stack(slopes, axis=-1)


def implied_virtual_input(
    controller: LinearizingController, x: np.ndarray, u: np.ndarray, v0: np.ndarray, iterations: int = 30
) -> np.ndarray:
    """The v for which ``controller`` sends ``u`` at ``x``: Newton steps with the controller's
    structured gain α (exact in one step for a structured correction; a residual Δu(x, v) converges
    while it varies slowly in v), starting from ``v0``."""
    structured = LinearizingController(controller.model, controller.config, correction=controller.correction)
    inverse = np.linalg.pinv(affine_terms(structured, x)[1])
    v = np.array(v0, dtype=float)
    for _ in range(1 if controller.residual is None else iterations):
        error = u - controller(x, v).u_cmd
        v = v + np.einsum("nij,nj->ni", inverse, error)
    return v


def offline_losses(controller: LinearizingController, steps: pl.DataFrame, episodes: pl.DataFrame, dt: float):
    """(ℓ_c per row, the implied v_c per row); NaN where ξ_{k+1} is not in the log."""
    x = correction_state(steps)
    v = implied_virtual_input(
        controller, x, steps.select(columns("u")).to_numpy(), steps.select(columns("v")).to_numpy()
    )
    return step_loss(v, xi(steps), next_xi(steps, episodes), dt), v


def unsolved_rows(controller: LinearizingController, steps: pl.DataFrame, v: np.ndarray) -> np.ndarray:
    """|u_k − c(x_k, v_k)| per row where it is over 1e-6 (1 + |u_k|): where the implied v did not
    solve the controller's law (a residual correction that is not invertible there); 0 elsewhere."""
    u = steps.select(columns("u")).to_numpy()
    error = np.abs(u - controller(correction_state(steps), v).u_cmd).max(axis=1)
    return np.where(error > 1e-6 * (1.0 + np.abs(u).max(axis=1)), error, 0.0)


def open_loop_error(steps: pl.DataFrame, v: np.ndarray, horizon: int, dt: float) -> np.ndarray:
    """Position error [m] of the double integrator driven by ``v`` (one row per step of ``steps``)
    ``horizon`` steps after each start ξ_s, against the logged position; one value per start whose
    window lies in one episode."""
    episode = steps["episode"].to_numpy()
    step = steps["step"].to_numpy()
    n = len(episode)
    starts = np.arange(max(n - horizon, 0))
    same = (episode[starts + horizon] == episode[starts]) & (step[starts + horizon] == step[starts] + horizon)
    starts = starts[same]
    y = steps.select(columns("y")).to_numpy()
    ydot = steps.select(columns("ydot")).to_numpy()
    predicted = y[starts] + horizon * dt * ydot[starts]
    for j in range(horizon):
        predicted += dt * dt * (horizon - j - 0.5) * v[starts + j]
    return np.linalg.norm(predicted - y[starts + horizon], axis=1)


def floor_losses(steps: pl.DataFrame, episodes: pl.DataFrame, dt: float) -> np.ndarray:
    """Per row, the least loss any virtual input reaches: min_v ‖B̄ v − H_k‖² = ‖(I − B̄ B̄⁺) H_k‖².
    H holds four numbers and B̄ v two, so what the positions and velocities disagree on (measurement
    noise, a sensor offset) is beyond every controller: no score goes below this floor."""
    a_bar, b_bar = discrete_reference(dt)
    h = next_xi(steps, episodes) - xi(steps) @ a_bar.T
    projected = h @ (b_bar @ np.linalg.pinv(b_bar)).T
    return np.sum((h - projected) ** 2, axis=1)


def offline_scores(
    controllers: dict[str, LinearizingController],
    heldout: pl.DataFrame,
    episodes: pl.DataFrame,
    dt: float,
    horizon: int = 25,
) -> tuple[dict, dict[str, np.ndarray]]:
    """Held-out one-step LFBL loss and ``horizon``-step open-loop position error of each controller,
    and how much of the nominal loss the others cut; with each controller's loss per held-out row."""
    rows, error, unsolved = {}, {}, {}
    for name, controller in controllers.items():
        rows[name], v = offline_losses(controller, heldout, episodes, dt)
        missed = unsolved_rows(controller, heldout, v)
        unsolved[name] = {
            "steps": int((missed > 0).sum()),
            "largest_input_error": float(missed.max(initial=0)),
        }
        errors = open_loop_error(heldout, v, horizon, dt)
        error[name] = float(np.mean(errors)) if len(errors) else float("nan")  # no episode that long
    loss = {name: float(np.nanmean(r)) for name, r in rows.items()}
    cut = {k: 1.0 - loss[k] / loss["nominal"] for k in loss if k != "nominal"}
    episode = heldout["episode"].to_numpy()
    summary = {
        "heldout_loss": loss,
        "open_loop_error": error,
        "open_loop_steps": horizon,
        "loss_cut": cut,
        "heldout_steps": int(heldout.height),
        "heldout_episodes": sorted(int(e) for e in np.unique(episode)),
        "episode_loss": {name: episode_spread(r, episode) for name, r in rows.items()},
        "implied_v_unsolved": unsolved,
        "floor_loss": float(np.nanmean(floor_losses(heldout, episodes, dt))),
    }
    return summary, rows


def episode_spread(loss: np.ndarray, episode: np.ndarray, trim: float = 0.1) -> dict[str, float]:
    """The per-episode mean loss's median, ``trim``-trimmed mean, standard deviation, min and max, and
    the trimmed mean of the steps (a handful of glitch steps can decide a plain mean)."""
    means = np.array([np.nanmean(loss[episode == e]) for e in np.unique(episode)])
    finite = np.sort(loss[np.isfinite(loss)])
    cut = int(trim * len(finite))
    return {
        "median": float(np.median(means)),
        "std": float(np.std(means)),
        "min": float(np.min(means)),
        "max": float(np.max(means)),
        "step_trimmed_mean": float(np.mean(finite[: len(finite) - cut])) if len(finite) else float("nan"),
    }


HORIZONS = (5, 25, 50)
"""The open-loop horizons [steps] the drive predictors are measured at."""
TAIL = 0.95
"""The quantile of the per-step loss that :func:`drive_predictors` calls the tail."""


def drive_predictors(
    controller: LinearizingController, steps: pl.DataFrame, episodes: pl.DataFrame, dt: float
) -> dict[str, float]:
    """The offline scores a correction can be ranked by before it is driven, on logged ``steps`` it
    was not fitted on (all lower is better): the mean one-step LFBL loss, the mean open-loop position
    error after each of :data:`HORIZONS` steps, and the tails (the :data:`TAIL` quantile) of the
    one-step loss and of the longest horizon's error, where a law that misleads the car shows first."""
    loss, v = offline_losses(controller, steps, episodes, dt)
    scores = {"one_step_loss": float(np.nanmean(loss)), "tail_loss": float(np.nanquantile(loss, TAIL))}
    for horizon in HORIZONS:
        errors = open_loop_error(steps, v, horizon, dt)
        scores[f"open_loop_{horizon}"] = float(np.mean(errors)) if len(errors) else float("nan")
        if horizon == HORIZONS[-1] and len(errors):
            scores[f"tail_open_loop_{horizon}"] = float(np.quantile(errors, TAIL))
    return scores


SATURATION_LIMIT = 0.5
"""The share of the scored steps on which a law may sit at its learner's gain bound
(:func:`gain_saturation`) before the rule ranks it after the others. A fit held at its bound wanted
more input gain than the bound allows and made up for the rest with its state-dependent drift, which
in closed loop acts on the law's own consequences: of 15 direct laws driven on the tyre car's
development roads it separated 14 (every law at its bound on more than half the steps, bar one
learned from noise-free odometry, lapped fewer roads than the nominal; every law below it, more),
where the input gain itself did not: laws at 3.2–4.0× lapped best and one held to 2.7× lost the car
(docs/experiments/tyres.md, "Smoothing the odometry")."""
AT_BOUND = 0.99
"""A step's input gain at or above this fraction of the bound counts as on the bound."""


def gain_ratios(
    controller: LinearizingController, nominal: LinearizingController, steps: pl.DataFrame
) -> np.ndarray:
    """Per step and input, ‖∂u_i/∂v‖ of the law over the nominal's (the difference quotient of a unit
    v, exact for the affine structured laws): how hard the law drives each input, shape (N, 2)."""
    x = correction_state(steps)
    zero = np.zeros((len(x), 2))

    def jacobian(law: LinearizingController) -> np.ndarray:
        at_zero = law(x, zero).u_cmd
        return np.stack([law(x, zero + np.eye(2)[j]).u_cmd - at_zero for j in range(2)], axis=-1)

    return np.linalg.norm(jacobian(controller), axis=2) / np.maximum(
        np.linalg.norm(jacobian(nominal), axis=2), 1e-12
    )


def input_gain(ratios: np.ndarray) -> float:
    """How hard the law drives its inputs against the nominal law, from its :func:`gain_ratios`: per
    input the median over the steps, and of the two the larger (1 for the nominal)."""
    return float(np.max(np.nanmedian(ratios, axis=0)))


def gain_saturation(ratios: np.ndarray, bound: float | None) -> float:
    """The share of steps on which some input's gain ratio (:func:`gain_ratios`) reaches
    :data:`AT_BOUND` of ``bound``, the largest gain the correction's learner allows (its file's
    ``gain_bound``); 0 for a learner that sets none."""
    if bound is None:
        return 0.0
    return float(np.mean((ratios >= AT_BOUND * bound).any(axis=1)))


def gain_distance(gain: float) -> float:
    """How far an input gain is from the nominal's 1, either way: |log gain| (a law that drives its
    input half as hard is as far off as one that drives it twice as hard). It ranked the tyre car's
    laws as their laps did with ρ = 0.795 on two road sets (docs/experiments/tyres.md); every report
    measures it beside the rule, which it is not part of."""
    return abs(float(np.log(gain))) if gain > 0 else float("inf")
