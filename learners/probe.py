"""How much of the nominal model's loss could any correction take from a log? A linear probe.

The floor ‖(I − B̄B̄⁺)H‖² says what no virtual input can explain; this says what the log's own signals
can. Per logged step the best virtual input is a*_k = B̄⁺ H_k; the probe fits the nominal model's error
a*_k − v̂_k (in the car's path frame) by ridge regression on the correction's inputs z, the applied u
and z·u (a drift and a gain correction, as :mod:`learners.direct` fits), then adds the previous
1, 2, … steps' z and u (a state that remembers: actuator lags, slow dynamics), and scores each fit by
the held-out LFBL loss, × the nominal's on the same steps. Where more history stops helping, what is
left between the best row and the floor is not predictable from these signals; a reference row fitted
on the *next* step's signals (which see the step's outcome, so no controller can use them) shows how
much of the remainder the car's own sensors did record.

It is linear: a learner can beat it where the error is nonlinear in z. It reads the log and prints;
it writes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np

from collectors.control.controller import LinearizingController
from collectors.control.features import correction_state, features
from learners.direct_model import FRAME, DirectConfig, feature_names, resolved
from learners.evaluate import controller_of, model_of
from learners.offline import offline_losses
from lfbl_data import Log
from lfbl_data.config import Domain
from lfbl_data.errors import LfblError
from lfbl_data.linear import discrete_reference, next_xi, xi
from lfbl_data.schema import columns
from lfbl_data.splits import heldout_episodes


@dataclass(frozen=True)
class ProbeConfig:
    """``lfbl-learn probe``: which fits to compare, and the held-out split they are scored on."""

    history: Annotated[tuple[int, ...], Domain(min_length=1, unique=True, ge=0, le=50)] = (0, 1, 3, 8)
    """the numbers of previous steps each fit sees besides the current one (one row each)"""
    inputs: Annotated[tuple[str, ...] | None, Domain(min_length=1, unique=True)] = None
    """the correction inputs z; None: lfbl-learn direct's defaults for this log"""
    ridges: Annotated[tuple[float, ...], Domain(min_length=1, ge=0, le=1e3)] = (0.0, 1e-5, 1e-4, 1e-3, 1e-2)
    """ridge weights (on the standardized regressors, per training step) each fit chooses from, on
    validation episodes split from the training ones; the held-out episodes never choose"""
    validation: Annotated[float, Domain(gt=0, lt=1)] = 0.2
    """fraction of the training episodes that choose the ridge weight"""
    holdout: Annotated[float, Domain(gt=0, lt=1)] = 0.2
    """fraction of episodes held out (as the learners' ``holdout``)"""
    split_seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """seed of the held-out split (as the learners' ``split_seed``: the same episodes they score on)"""
    seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """seed of the validation split"""


@dataclass
class _Steps:
    """The log's steps in episode order with what every fit needs."""

    episode: np.ndarray
    signals: np.ndarray
    """per step: z, then u"""
    error: np.ndarray
    """a* − v̂_nominal in the path frame"""
    v_nominal: np.ndarray
    rotation: np.ndarray
    """(cos θ, sin θ) of the path frame"""
    h: np.ndarray
    usable: np.ndarray


def _steps(log: Log, inputs: tuple[str, ...] | None) -> _Steps:
    steps = log.steps.sort(["episode", "step"])
    names = feature_names(resolved(DirectConfig(inputs=inputs), log))
    a_bar, b_bar = discrete_reference(log.dt)
    h = next_xi(steps, log.episodes) - xi(steps) @ a_bar.T
    phi = features(names, correction_state(steps))
    nominal = LinearizingController(model_of(log), controller_of(log))
    _, v_nominal = offline_losses(nominal, steps, log.episodes, log.dt)
    u = steps.select(columns("u")).to_numpy()
    c, s = phi[:, 3], phi[:, 4]
    world = h @ np.linalg.pinv(b_bar).T - v_nominal
    error = np.stack([c * world[:, 0] + s * world[:, 1], -s * world[:, 0] + c * world[:, 1]], axis=1)
    signals = np.column_stack([phi[:, len(FRAME) :], u])
    usable = (
        np.isfinite(h).all(axis=1)
        & ~steps["speed_guard"].to_numpy()
        & np.isfinite(signals).all(axis=1)
        & np.isfinite(error).all(axis=1)
    )
    return _Steps(steps["episode"].to_numpy(), signals, error, v_nominal, np.stack([c, s], 1), h, usable)


def _shifted(data: _Steps, by: int) -> np.ndarray:
    """The signals ``by`` steps earlier (``by`` < 0: later) in the same episode; NaN elsewhere."""
    index = np.arange(len(data.signals)) - by
    inside = (index >= 0) & (index < len(index))
    index = np.clip(index, 0, len(index) - 1)
    same = inside & (data.episode[index] == data.episode)
    return np.where(same[:, None], data.signals[index], np.nan)


def _design(data: _Steps, history: int, lead: bool = False) -> np.ndarray:
    z, u = data.signals[:, :-2], data.signals[:, -2:]
    parts = [z, u, z * u[:, :1], z * u[:, 1:], *(_shifted(data, k) for k in range(1, history + 1))]
    if lead:
        parts.append(_shifted(data, -1))
    return np.column_stack(parts)


def _fit_loss(data: _Steps, design: np.ndarray, train: np.ndarray, test: np.ndarray, ridge: float, dt: float):
    """Per test step, the loss of v̂_nominal plus the ridge fit of the error on ``design``."""
    mean, std = design[train].mean(axis=0), design[train].std(axis=0)
    std = np.where(std > 1e-12, std, 1.0)
    x = np.column_stack([(design - mean) / std, np.ones(len(design))])
    penalty = ridge * train.sum() * np.diag(np.r_[np.ones(design.shape[1]), 0.0])
    # least squares, not solve: with no ridge a constant or repeated regressor leaves the system singular
    weights = np.linalg.lstsq(x[train].T @ x[train] + penalty, x[train].T @ data.error[train], rcond=None)[0]
    along, across = (x[test] @ weights).T
    c, s = data.rotation[test].T
    v = data.v_nominal[test] + np.stack([c * along - s * across, s * along + c * across], axis=1)
    return np.sum((v @ discrete_reference(dt)[1].T - data.h[test]) ** 2, axis=1)


def _chosen(data: _Steps, design: np.ndarray, split: tuple, config: ProbeConfig, dt: float) -> dict:
    """The held-out loss (mean) of the fit whose ridge weight did best on validation."""
    fit, validation, train, test = split
    scores = {r: float(np.mean(_fit_loss(data, design, fit, validation, r, dt))) for r in config.ridges}
    ridge = min(scores, key=scores.__getitem__)
    return {"loss": float(np.mean(_fit_loss(data, design, train, test, ridge, dt))), "ridge": ridge}


def probe(log: Log, config: ProbeConfig) -> dict:
    """Held-out loss × the nominal's for each history length, the next-step reference and the floor,
    all on the same held-out steps (those with the longest history in their episode).

    Raises:
        LfblError: too few usable steps to fit the longest history.
    """
    data = _steps(log, config.inputs)
    longest = max(config.history)
    designs = {h: _design(data, h) for h in config.history}
    lead = _design(data, longest, lead=True)
    rows = data.usable & np.isfinite(designs[longest]).all(axis=1) & np.isfinite(lead).all(axis=1)
    episodes = np.unique(data.episode)
    held = np.isin(data.episode, heldout_episodes(episodes, config.holdout, config.split_seed))
    train, test = rows & ~held, rows & held
    checking = np.isin(
        data.episode, heldout_episodes(np.unique(data.episode[~held]), config.validation, config.seed + 1)
    )
    split = (train & ~checking, train & checking, train, test)
    if split[0].sum() <= lead.shape[1] or split[1].sum() == 0 or test.sum() == 0:
        raise LfblError(
            f"the log has {int(split[0].sum())} training, {int(split[1].sum())} validation and "
            f"{int(test.sum())} held-out steps with {longest} steps of history; the probe needs more than "
            f"{lead.shape[1]} training steps and one of each other: shorten history or use a longer log"
        )
    b_bar = discrete_reference(log.dt)[1]
    nominal = float(np.mean(np.sum((data.v_nominal[test] @ b_bar.T - data.h[test]) ** 2, axis=1)))
    floor = data.h[test] - data.h[test] @ (b_bar @ np.linalg.pinv(b_bar)).T  # what no v produces

    def scored(design: np.ndarray) -> dict:
        chosen = _chosen(data, design, split, config, log.dt)
        return {"vs_nominal": chosen["loss"] / nominal, "ridge": chosen["ridge"]}

    return {
        "nominal_loss": nominal,
        "heldout_steps": int(test.sum()),
        "heldout_episodes": sorted(int(e) for e in np.unique(data.episode[test])),
        "floor": float(np.mean(np.sum(floor**2, axis=1))) / nominal,
        "history": {str(h): scored(designs[h]) for h in sorted(config.history)},
        "next_step": scored(lead),
    }


def probe_lines(result: dict) -> list[str]:
    """The probe's printout: one row per fit, × the nominal's held-out loss."""
    held = result["heldout_episodes"]
    episodes = ", ".join(map(str, held[:8])) + (f", … ({len(held)} episodes)" if len(held) > 8 else "")
    ratio = lambda r: f"{r:.3f}" if r >= 0.01 else f"{r:.1e}"  # noqa: E731
    lines = [
        f"held-out one-step LFBL loss × the nominal's ({result['nominal_loss']:.3e}) on episodes {episodes} "
        f"({result['heldout_steps']:,} steps: those with {max(map(int, result['history']))} earlier steps "
        "in their episode)",
        f"  {'floor: no virtual input goes below':62s} {ratio(result['floor'])}",
    ]
    for history, row in result["history"].items():
        what = {"0": "linear in z, u and z·u", "1": "… and the previous step's"}.get(
            history, f"… and the previous {history} steps'"
        )
        lines.append(f"  {what:62s} {ratio(row['vs_nominal'])}   (ridge {row['ridge']:g})")
    ahead = "… and the next step's (it sees the outcome: no controller can)"
    lines.append(f"  {ahead:62s} {ratio(result['next_step']['vs_nominal'])}")
    best = min(row["vs_nominal"] for row in result["history"].values())
    lines.append(
        f"a correction of these inputs and this history explains down to about {ratio(best)}× (linear); "
        "a learner may beat it only where the error is nonlinear in them"
    )
    return lines
