"""Direct LFBL's correction and loss: its config, the corrected forward model (:class:`ForwardCorrection`),
the logged steps as tensors and the per-step loss the trainer (:mod:`learners.direct`) descends."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import polars as pl
import torch
from torch import nn

from collectors.control.features import (
    FEATURES,
    FEEDBACK_FEATURES,
    MEASURED,
    correction_state,
    features,
    has_measured,
)
from collectors.plants.bicycle import BicycleParams
from collectors.plants.registry import plant_kind
from learners.lstsq import achieved_acceleration
from learners.matrix_ops import guarded as guarded_speed
from lfbl_data import Log
from lfbl_data.config import ConfigError, Domain
from lfbl_data.errors import LfblError
from lfbl_data.linear import discrete_reference, next_xi, xi
from lfbl_data.schema import columns

FRAME = ("V", "sin_beta", "cos_beta", "cos_theta", "sin_theta")
"""The features every direct correction reads first: the nominal model and the path frame need them."""
DEFAULT_INPUTS = ("V", "sin_beta", "V_sin_beta", "V2_sin_beta")
"""The network's default inputs z: heading-free, and for the linear model they span the bicycle's
mismatches in l_r (V² sin β), drag (V) and the input gains (1)."""


@dataclass(frozen=True)
class DirectConfig:
    """``lfbl-learn direct``: the correction's form, its training and the held-out split."""

    model: Literal["auto", "linear+mlp", "mlp", "linear"] = "auto"
    """the map from inputs z to the correction's six numbers: linear in z plus an MLP (the linear part
    extrapolates beyond the logged states, the MLP fits what it misses), an MLP alone, or linear;
    auto: linear on the simulated bicycle (its mismatches lie in the span of the default inputs, and
    an MLP extrapolates worse to task states the log lacks), linear+mlp on CarRacing and recorded cars"""
    inputs: Annotated[tuple[str, ...] | None, Domain(min_length=1, unique=True)] = None
    """the features z the correction sees (names in collectors/control/features.py; heading-free ones
    keep it the same in every direction); None: V, sin β, V sin β, V² sin β, and on an imported log
    every measured signal it holds but the car's own commands (yaw rate, lateral velocity, the IMU's
    lateral acceleration, roll, wheel speeds, …) and V × yaw rate. Never by default the actuators'
    state (FEEDBACK_FEATURES: CarRacing's lag, a recorded car's previous inputs and steering command,
    and its longitudinal acceleration, which the last acceleration command sets),
    which the law's own commands set, so a correction on it feeds back on itself in closed loop (on
    CarRacing it cut the one-step loss 48 % against 12 % without, and spun the car:
    docs/experiments/know-before-you-drive.md); name them here to use them anyway (with a warning)"""
    hidden_units: Annotated[tuple[int, ...], Domain(min_length=1, ge=1, le=4096)] = (64, 64)
    """the MLP's hidden layers (model = mlp or linear+mlp)"""
    gains: Literal["auto", "learned", "nominal"] = "auto"
    """learned: the correction may rescale and couple the inputs' effect (G); nominal: it corrects the
    drift only (G = I); auto: nominal on CarRacing, whose actuators lag (a one-step fit there
    quartered the slip rate's gain, g₂₂ ≈ 0.28, and its inverse then overdrove the steering: on
    validation tracks 4000–4005 the stack scored 552–817 against the nominal's 932), learned elsewhere"""
    gain_range: Annotated[float, Domain(gt=0, le=5)] = 1.4
    """|log| of the largest factor the correction may scale an input's effect by (1.4: 0.25× … 4×)"""
    coupling_max: Annotated[float, Domain(ge=0, lt=1)] = 0.5
    """largest cross-coupling the correction may add between the two inputs (keeps det G > 0)"""
    target: Literal["auto", "discrete", "continuous"] = "auto"
    """the loss minimized: the discrete LFBL loss ‖B̄ v̂ − H‖² (what the offline scorer computes), or
    ‖v̂ − a‖² with a the continuous-time acceleration at the step's start (as lstsq's target; it
    converges to the exact correction on noise-free states, and amplifies measurement noise);
    auto: continuous on the simulated bicycle, discrete on CarRacing and recorded cars"""
    regularization: Annotated[float, Domain(ge=0, le=1e6)] = 1e-2
    """weight of the penalty on the MLP part's output, in units of the nominal loss: it pulls the MLP
    towards zero (the nominal model), so the linear part explains what it can; the linear part is
    not penalized (a penalty there biases an exact fit: 1e-2 cost 2 points of E1's open-loop gap)"""
    lr: Annotated[float, Domain(gt=0, le=1)] = 3e-3
    """Adam's initial learning rate"""
    batch_size: Annotated[int, Domain(ge=1, le=1_000_000)] = 512
    """rows per gradient step"""
    max_epochs: Annotated[int, Domain(ge=1, le=100_000)] = 300
    """epochs at most"""
    epoch_rows: Annotated[int, Domain(ge=1, le=10**9)] = 65_536
    """training steps an epoch draws: a pass over them all, or on a larger log this many (the next
    slice of a shuffled pass), so the defaults cost at most 300 × 128 gradient steps on a log of any
    size (a log of 10⁵ steps trains 64,000 of them: a pass an epoch, as before)"""
    polish_iterations: Annotated[int, Domain(ge=0, le=100_000)] = 300
    """L-BFGS iterations on the training steps after the last epoch (0: none); kept only where the
    validation loss improves"""
    polish_rows: Annotated[int, Domain(ge=1, le=10**9)] = 262_144
    """training steps the L-BFGS polish fits: all of them, or a seeded sample this large on a
    larger log (each iteration is a pass over them)"""
    patience: Annotated[int, Domain(ge=1, le=10_000)] = 8
    """epochs without a better validation loss before the learning rate is cut (×0.3); training stops
    after three cuts without improvement"""
    validation: Annotated[float, Domain(gt=0, lt=1)] = 0.2
    """fraction of the training episodes that select the epoch (early stopping)"""
    holdout: Annotated[float, Domain(gt=0, lt=1)] = 0.2
    """fraction of episodes held out for evaluation"""
    split_seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """seed of the held-out split of the log's episodes, apart from ``seed`` so that every learner of a
    run (any seed) is scored on the same held-out episodes; change it to see another split"""
    seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """seed of the validation split, the initialization and the minibatch order"""

    def __post_init__(self) -> None:
        if unknown := [name for name in self.inputs or () if name not in FEATURES]:
            raise ConfigError(f"unknown input feature(s) {unknown}; the features are {sorted(FEATURES)}")

    def unread(self) -> dict[str, str]:
        """The settings this config never reads, each with why."""
        out = {"hidden_units": "model = 'linear' has no MLP"} if self.model == "linear" else {}
        if self.gains == "nominal":
            out |= dict.fromkeys(("gain_range", "coupling_max"), "gains = 'nominal' holds G = I")
        return out

    def refuse_unread(self, given: list[str]) -> None:
        """Refuse the settings this config never reads that a user gave (``given``: keys set, even
        to their default) or changed from their defaults, naming why (a user's config only: an
        ``auto`` resolved for a log is not refused)."""
        unread = self.unread()
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        changed = [k for k in unread if getattr(self, k) != defaults[k]]
        if ignored := list(dict.fromkeys(k for k in [*given, *changed] if k in unread)):
            raise ConfigError(
                f"{', '.join(ignored)} would change nothing ({unread[ignored[0]]}), so the correction would "
                "be the same without it: drop it, or choose the model or gains that use it"
            )


class TrainingDiverged(LfblError):
    """A loss became NaN or inf; the last good checkpoint is kept."""


class ForwardCorrection(nn.Module):
    """features (rows, len(FRAME) + len(inputs)) → the corrected forward model's path-frame terms."""

    def __init__(
        self, config: DirectConfig, model: BicycleParams, speed_floor: float, z_mean, z_std, b_scale
    ):
        super().__init__()
        self.k_a, self.k_b, self.drag, self.l_r = (
            model.accel_gain,
            model.slip_rate_gain,
            model.drag,
            model.l_r,
        )
        self.speed_floor = speed_floor
        self.gain_range, self.coupling_max = config.gain_range, config.coupling_max
        self.fixed_gains = config.gains == "nominal"
        self.register_buffer("z_mean", torch.as_tensor(z_mean, dtype=torch.float32))
        self.register_buffer("z_std", torch.as_tensor(z_std, dtype=torch.float32))
        self.register_buffer("b_scale", torch.as_tensor(b_scale, dtype=torch.float32))
        self.linear = _zero(nn.Linear(len(z_mean), 6)) if "linear" in config.model else None
        self.mlp = None
        if "mlp" in config.model:
            layers: list[nn.Module] = []
            width = len(z_mean)
            for units in config.hidden_units:
                layers += [nn.Linear(width, units), nn.Tanh()]
                width = units
            self.mlp = nn.Sequential(*layers, _zero(nn.Linear(width, 6)))

    def raw(self, phi: torch.Tensor) -> torch.Tensor:
        """The six outputs for the inputs z (the columns after FRAME): the linear part plus the MLP."""
        z = (phi[:, len(FRAME) :] - self.z_mean) / self.z_std
        parts = [part(z) for part in (self.linear, self.mlp) if part is not None]
        return parts[0] if len(parts) == 1 else parts[0] + parts[1]

    def terms(self, phi: torch.Tensor):
        """(speed V_g guarded, path-frame b_p, G's entries g11 g12 g21 g22, cos θ, sin θ, raw)."""
        speed, sin_beta = phi[:, 0], phi[:, 1]
        cos_t, sin_t = phi[:, 3], phi[:, 4]
        guarded = guarded_speed(speed, self.speed_floor)  # in float64: ±floor exactly where |V| < floor
        raw = self.raw(phi)
        b = torch.stack([-self.drag * speed, speed * speed * sin_beta / self.l_r], dim=-1)
        b = b + self.b_scale * raw[:, :2]
        if self.fixed_gains:  # G = I: the drift alone is corrected
            raw = torch.cat([raw[:, :2], torch.zeros_like(raw[:, 2:])], dim=-1)
        scale = torch.exp(self.gain_range * torch.tanh(raw[:, 2:4]))
        coupling = self.coupling_max * torch.tanh(raw[:, 4:6])
        g = (scale[:, 0], scale[:, 0] * coupling[:, 0], scale[:, 1] * coupling[:, 1], scale[:, 1])
        return guarded, b, g, cos_t, sin_t, raw

    def implied_v(self, phi: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """v̂ = R(θ) [b_p + D_m G u]: the virtual input the corrected law implies for the applied u."""
        guarded, b, (g11, g12, g21, g22), c, s, _ = self.terms(phi)
        along = b[:, 0] + self.k_a * (g11 * u[:, 0] + g12 * u[:, 1])
        across = b[:, 1] + self.k_b * guarded * (g21 * u[:, 0] + g22 * u[:, 1])
        return torch.stack([c * along - s * across, s * along + c * across], dim=-1)

    def forward(self, phi: torch.Tensor) -> torch.Tensor:
        """(Δβ, Δα) as six numbers, Δα row-major: the inverse law minus the nominal's."""
        guarded, b, (g11, g12, g21, g22), c, s, _ = self.terms(phi)
        det = g11 * g22 - g12 * g21
        d1, d2 = self.k_a, self.k_b * guarded
        # α_p = G⁻¹ D⁻¹ Rᵀ and β_p = −G⁻¹ D⁻¹ b_p; the nominal's are the same with G = I, Δb = 0
        w = torch.stack([torch.stack([g22 / d1, -g12 / d2], -1), torch.stack([-g21 / d1, g11 / d2], -1)], -2)
        w = w / det[:, None, None]
        rt = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)
        alpha = w @ rt
        alpha_m = nominal_alpha(c, s, d1, d2)
        b_m = torch.stack([-self.drag * phi[:, 0], phi[:, 0] ** 2 * phi[:, 1] / self.l_r], dim=-1)
        beta = -(w @ b[:, :, None])[:, :, 0]
        beta_m = -torch.stack([b_m[:, 0] / d1, b_m[:, 1] / d2], dim=-1)
        return torch.cat([beta - beta_m, (alpha - alpha_m).reshape(-1, 4)], dim=-1)

    def penalty(self, phi: torch.Tensor) -> torch.Tensor:
        """The MLP part's size in the correction's own units (0 at the nominal model); the linear part
        is not penalized, so where it spans the mismatch it converges to the exact correction."""
        if self.mlp is None:
            return torch.zeros((), dtype=phi.dtype)
        z = (phi[:, len(FRAME) :] - self.z_mean) / self.z_std
        return (self.mlp(z) ** 2).sum(dim=-1).mean()

    def at_bound(self, phi: torch.Tensor, near: float) -> float:
        """The share of ``phi``'s rows on which the law drives either input ``near`` times e^gain_range
        as hard as the nominal law or harder (a row of α against α_m's, as
        :func:`learners.offline.gain_ratios` measures it); 0 with the nominal's gains."""
        if self.fixed_gains:
            return 0.0
        guarded, _, _, c, s, _ = self.terms(phi)
        d1, d2 = self.k_a, self.k_b * guarded
        alpha_m = nominal_alpha(c, s, d1, d2)
        alpha = alpha_m + self.forward(phi)[:, 2:].reshape(-1, 2, 2)
        ratio = torch.linalg.norm(alpha, dim=2) / torch.linalg.norm(alpha_m, dim=2)
        return float((ratio >= near * np.exp(self.gain_range)).any(dim=1).double().mean())

    def min_det(self, phi: torch.Tensor) -> float:
        """The smallest det α_p / det α_m = 1 / det G over ``phi``."""
        _, _, (g11, g12, g21, g22), *_ = self.terms(phi)
        return float((1.0 / (g11 * g22 - g12 * g21)).min())


def nominal_alpha(c: torch.Tensor, s: torch.Tensor, d1, d2) -> torch.Tensor:
    """α_m = D⁻¹ Rᵀ for the path angle's (cos θ, sin θ) and the model's input gains D = diag(d1, d2)."""
    return torch.stack([torch.stack([c / d1, s / d1], -1), torch.stack([-s / d2, c / d2], -1)], -2)


def _zero(layer: nn.Linear) -> nn.Linear:
    """``layer`` with zero weights and bias: the correction starts at the nominal model."""
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def feature_names(config: DirectConfig) -> tuple[str, ...]:
    return (*FRAME, *config.inputs)


@dataclass
class Steps:
    """Logged steps as tensors: features φ, applied u, the target t (H = ξ_{k+1} − Ā ξ_k for the
    discrete loss, the continuous-time acceleration for the continuous one), the nominal's loss."""

    phi: torch.Tensor
    u: torch.Tensor
    target: torch.Tensor
    nominal: float
    """the nominal controller's mean loss on these rows (set by the trainer: the loss of the v the
    nominal law implies for the applied u, which on a simulated log with input noise is not the
    logged v)"""

    @property
    def rows(self) -> int:
        return len(self.u)

    def gathered(self, rows: torch.Tensor) -> Steps:
        return Steps(self.phi[rows], self.u[rows], self.target[rows], self.nominal)

    def epoch(self, index: int, size: int, generator: torch.Generator, seed: int) -> Steps:
        """The rows of epoch ``index`` in the order it takes them: all rows shuffled by ``generator``
        where there are at most ``size`` of them, else the epoch's slice of a shuffled pass (each
        pass shuffled by ``seed`` and its number, so a resumed run takes the same rows)."""
        if self.rows <= size:
            return self.gathered(torch.randperm(self.rows, generator=generator))
        per_pass = -(-self.rows // size)
        shuffle = torch.Generator().manual_seed(seed * 1_000_003 + index // per_pass)
        order = torch.randperm(self.rows, generator=shuffle)
        slot = index % per_pass
        return self.gathered(order[slot * size : (slot + 1) * size])

    def sample(self, size: int, seed: int) -> Steps:
        """All rows, or a seeded random ``size`` of them where there are more."""
        if self.rows <= size:
            return self
        return self.gathered(torch.randperm(self.rows, generator=torch.Generator().manual_seed(seed))[:size])


class DiskSteps:
    """Training steps in a file of float64 rows (φ, u, target), for a log larger than memory: written
    a frame at a time, read back an epoch at a time as random blocks of :attr:`BLOCK` consecutive
    rows, shuffled together (the batches of an epoch mix 64 places of the log at the defaults)."""

    BLOCK = 1024

    def __init__(self, path: Path, features: int) -> None:
        self.path, self.features = path, features
        self.width = features + 4
        self.rows = 0
        self.nominal = float("nan")
        self._file = path.open("wb")

    def append(self, data: Steps) -> None:
        np.hstack([data.phi.numpy(), data.u.numpy(), data.target.numpy()]).tofile(self._file)
        self.rows += data.rows

    def done(self) -> DiskSteps:
        """Close the file for writing; the store is ready to read."""
        self._file.close()
        return self

    def _blocks(self, size: int, rng: np.random.Generator) -> Steps:
        count = -(-self.rows // self.BLOCK)
        chosen = np.sort(rng.choice(count, size=min(count, -(-size // self.BLOCK)), replace=False))
        with self.path.open("rb") as f:
            parts = []
            for block in chosen:
                f.seek(int(block) * self.BLOCK * self.width * 8)
                parts.append(np.fromfile(f, dtype=np.float64, count=self.BLOCK * self.width))
        rows = np.concatenate(parts).reshape(-1, self.width)
        rows = torch.as_tensor(rows[rng.permutation(len(rows))[:size]])
        f = self.features
        return Steps(rows[:, :f], rows[:, f : f + 2], rows[:, f + 2 :], self.nominal)

    def epoch(self, index: int, size: int, generator: torch.Generator, seed: int) -> Steps:
        """``size`` rows of random blocks, seeded by ``seed`` and the epoch (``generator`` unused:
        a resumed run takes the same rows)."""
        return self._blocks(size, np.random.default_rng([seed, index]))

    def sample(self, size: int, seed: int) -> Steps:
        """All rows (where they fit ``size``), or ``size`` rows of random blocks."""
        return self._blocks(min(size, self.rows), np.random.default_rng([seed, 2**31]))


def tensors(
    steps: pl.DataFrame, episodes: pl.DataFrame, dt: float, names: tuple[str, ...], target: str
) -> Steps:
    """The rows whose successor is in the log (their target is finite) and whose speed is above the
    controller's guard, as tensors for ``target``."""
    if target == "discrete":
        goal = next_xi(steps, episodes) - xi(steps) @ discrete_reference(dt)[0].T
    else:
        goal = achieved_acceleration(steps, episodes, dt, "continuous")
    rows = np.isfinite(goal).all(axis=1) & ~steps["speed_guard"].to_numpy()
    phi = features(names, correction_state(steps)[rows])
    if bad := [n for n, ok in zip(names, np.isfinite(phi).all(axis=0), strict=True) if not ok]:
        raise LfblError(
            f"the input feature(s) {bad} are not finite on every usable step of this log (a measured "
            "signal the import was not given?): map them at import (lfbl-import's signals table) or drop "
            "them from inputs"
        )
    u = steps.select(columns("u")).to_numpy()[rows]
    as_tensor = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    return Steps(as_tensor(phi), as_tensor(u), as_tensor(goal[rows]), float("nan"))


def target_map(target: str, dt: float) -> torch.Tensor:
    """M of the loss ‖M v̂ − t‖²: B̄ for the discrete target, the identity for the continuous one."""
    return torch.as_tensor(
        discrete_reference(dt)[1] if target == "discrete" else np.eye(2), dtype=torch.float64
    )


def step_losses(module: ForwardCorrection, data: Steps, m: torch.Tensor) -> torch.Tensor:
    """ℓ_k = ‖M v̂_k − t_k‖² per row (:func:`target_map`)."""
    return ((module.implied_v(data.phi, data.u) @ m.T - data.target) ** 2).sum(dim=-1)


def residual_scale(module: ForwardCorrection, data: Steps, m: torch.Tensor) -> np.ndarray:
    """The spread of the nominal model's acceleration error per path-frame axis (Δb's unit), from
    ``module`` at its zero initial output."""
    achieved = torch.linalg.lstsq(m, data.target.T).solution.T  # the acceleration the step shows
    with torch.no_grad():
        error = achieved - module.implied_v(data.phi, data.u)
    c, s = data.phi[:, 3], data.phi[:, 4]
    spread = torch.stack([c * error[:, 0] + s * error[:, 1], -s * error[:, 0] + c * error[:, 1]]).std(dim=1)
    return np.where(spread.numpy() > 1e-9, spread.numpy(), 1.0)


def resolved(config: DirectConfig, log: Log) -> DirectConfig:
    """``config`` with its automatic settings made concrete for ``log`` (written to config.toml)."""
    simulated = plant_kind(log.plant_kind).simulated
    if config.target == "auto":  # as lstsq: noise-free simulated states take the continuous target
        config = dataclasses.replace(config, target="continuous" if simulated else "discrete")
    if config.model == "auto":
        config = dataclasses.replace(config, model="linear" if simulated else "linear+mlp")
    if config.gains == "auto":
        config = dataclasses.replace(config, gains="nominal" if log.plant_kind == "carracing" else "learned")
    if config.inputs is None:
        extra: tuple[str, ...] = ()
        if has_measured(log.steps):  # every measured signal but the car's own commands (feedback)
            x = correction_state(log.steps)
            measured = [n for n in MEASURED if n not in FEEDBACK_FEATURES]
            extra = (*(n for n in measured if np.isfinite(features((n,), x)).all()), "V_yaw_rate")
        config = dataclasses.replace(config, inputs=(*DEFAULT_INPUTS, *extra))
    return config
