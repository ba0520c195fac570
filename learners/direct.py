"""Direct LFBL: fit the correction by gradient descent on the discrete LFBL loss of the logged steps.

Least squares fits u − β_m − α_m ã in *input* space with the measured acceleration ã as a regressor;
on a real car ã is noisy (errors in variables) and that fit can drive α towards singular while the
loss that matters rises. This learner minimizes that loss itself. A corrected law u = β_p + α_p v
implies, for a logged input u_k, the virtual input v̂_k = α_p⁻¹ (u_k − β_p): exactly what the offline
scorer (:mod:`learners.offline`) computes, scored by ℓ_k = ‖B̄ v̂_k − H_k‖². So the learner fits the
*forward* map v̂ = b_p(x) + A_p(x) u and hands the controller its closed-form inverse.

The correction lives in the car's path frame (unit vectors e(θ), e⊥(θ), θ = ψ + β), where a car's
dynamics do not depend on which way it faces:

    v̂ = R(θ) [ b_m + Δb(z) + D_m · G(z) · u ],   b_m = (−c_d V, V² sin β / l_r),   D_m = diag(k_a, k_b V)

with z the heading-free inputs (V, β and any extra features). Δb is an acceleration scaled by the
nominal residual's spread; G = diag(e^s) [[1, m₁], [m₂, 1]] with |s| ≤ ``gain_range`` and
|m| ≤ ``coupling_max`` (tanh-bounded), so det G ≥ e^(s₁+s₂)(1 − coupling_max²) > 0: the corrected α
is well conditioned by construction. Zero output is the nominal model, where training starts (the
output layers are zero-initialized) and where the penalty ``regularization`` pulls the MLP part.

``model = "linear+mlp"`` (the default on CarRacing and recorded cars) maps z linearly plus through a
small MLP, so the correction extrapolates linearly beyond the logged states; ``"mlp"`` and ``"linear"``
(the default on the simulated bicycle) use one part alone (the same bounded heads).
Training: Adam on minibatches of the training episodes, the learning rate cut on a validation plateau,
the best validation epoch kept (early stopping), then a full-batch L-BFGS polish of it, kept where it
validates better; every epoch is checkpointed with the optimizer and RNG states, so ``--resume``
continues exactly. The export is the inverse law as a TorchScript and an
ONNX module (a ``structured-policy`` correction: features → (Δβ, Δα)).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import polars as pl
import torch
from torch import nn
from tqdm import tqdm

from collectors.control.coverage import data_coverage
from collectors.control.features import FEATURES, MEASURED, correction_state, features, has_measured
from collectors.plants.bicycle import BicycleParams
from collectors.plants.registry import plant_kind
from learners.evaluate import controller_of, fitted_for, model_of, split_episodes, split_steps
from learners.export import export_onnx, export_torchscript, torch_write
from learners.lstsq import achieved_acceleration
from learners.run_dir import RunDir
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
    """the features z the correction sees (names in collectors/control/corrections.py; heading-free ones keep
    it the same in every direction); None: V, sin β, V sin β, V² sin β, and on an imported log every
    measured signal it holds (yaw rate, previous inputs, wheel speeds, …) and V × yaw rate. Not
    CarRacing's lag features: they are the actuators' state, which the law's own commands set, so a
    correction on them feeds back on itself in closed loop (on CarRacing they cut the one-step loss
    48 % against 12 % without them, and spun the car: docs/experiments.md)"""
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
    """passes over the training steps at most"""
    polish_iterations: Annotated[int, Domain(ge=0, le=100_000)] = 300
    """L-BFGS iterations on the whole training set after the last epoch (0: none); kept only where
    the validation loss improves"""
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
        floor = torch.where(speed < 0, -self.speed_floor, self.speed_floor)
        guarded = torch.where(speed.abs() < self.speed_floor, floor, speed)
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
        alpha_m = torch.stack([torch.stack([c / d1, s / d1], -1), torch.stack([-s / d2, c / d2], -1)], -2)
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

    def min_det(self, phi: torch.Tensor) -> float:
        """The smallest det α_p / det α_m = 1 / det G over ``phi``."""
        _, _, (g11, g12, g21, g22), *_ = self.terms(phi)
        return float((1.0 / (g11 * g22 - g12 * g21)).min())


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
        if has_measured(log.steps):
            x = correction_state(log.steps)
            extra = (*(n for n in MEASURED if np.isfinite(features((n,), x)).all()), "V_yaw_rate")
        config = dataclasses.replace(config, inputs=(*DEFAULT_INPUTS, *extra))
    return config


class DirectTrainer:
    """One direct-LFBL run in one folder; :meth:`run` trains from epoch 0 or from the checkpoint."""

    def __init__(self, config: DirectConfig, log: Log, out: Path) -> None:
        self.config = config = resolved(config, log)
        self.log = log
        self.run_dir = RunDir(out)
        self.checkpoint = self.run_dir.path / "checkpoint.pt"
        train, self.heldout_steps = split_episodes(log, config.holdout, config.split_seed)
        self.coverage = data_coverage(train)
        fit, validation = split_steps(train, config.validation, config.seed + 1)
        names = feature_names(config)
        self.train = tensors(fit, log.episodes, log.dt, names, config.target)
        self.validation = tensors(validation, log.episodes, log.dt, names, config.target)
        if self.train.rows < 10 or self.validation.rows < 1:
            raise LfblError(
                f"the log has {self.train.rows} usable training and {self.validation.rows} validation steps "
                "(steps above the speed guard with a successor): collect more or longer episodes"
            )
        self.target_map = target_map(config.target, log.dt)
        z = self.train.phi[:, len(FRAME) :].numpy()
        z_std = z.std(axis=0)
        torch.manual_seed(config.seed)
        self.module = ForwardCorrection(
            config,
            model_of(log),
            controller_of(log).speed_floor,
            z.mean(axis=0),
            np.where(z_std > 1e-9, z_std, 1.0),
            np.ones(2),
        ).double()
        self.module.b_scale.copy_(torch.as_tensor(residual_scale(self.module, self.train, self.target_map)))
        with torch.no_grad():  # the nominal controller's loss: the v it implies for the applied u
            for data in (self.train, self.validation):
                data.nominal = float(step_losses(self.module, data, self.target_map).mean())
        self.optimizer = torch.optim.Adam(self.module.parameters(), lr=config.lr)
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.optimizer, factor=0.3, patience=config.patience
        )
        self.generator = torch.Generator().manual_seed(config.seed)
        self.epoch, self.wall, self.cuts_since_best = 0, 0.0, 0
        self.polished: dict | None = None
        self.polish_done = False
        self.epoch_rows: list[dict] = []
        """the metrics.csv rows of the current epoch (a checkpoint keeps them)"""
        """the L-BFGS polish of the best epoch (:meth:`_polish`), where it validated better"""
        self.best = {"epoch": 0, "loss": self.validation_loss(), "state": self._state_dict()}

    def _state_dict(self) -> dict:
        return {k: v.detach().clone() for k, v in self.module.state_dict().items()}

    def heldout_loss(self) -> float:
        """Mean one-step LFBL loss of the current correction on the held-out episodes, as SAC's
        metrics.csv has it (for the learning curve; never used to select): replayed one plant step on a
        simulated plant, offline on the logged steps elsewhere."""
        from collectors.control.corrections import PolicyStructured, with_correction
        from learners.evaluate import limits_of, one_step_loss, plant_of
        from learners.offline import offline_losses

        module = ExportedCorrection(self.module).eval()

        def policy(phi: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return module(torch.as_tensor(phi)).numpy()

        correction = PolicyStructured(feature_names(self.config), policy, np.ones(6))
        controller = with_correction(model_of(self.log), controller_of(self.log), correction)
        steps, log = self.heldout_steps, self.log
        if plant_kind(log.plant_kind).simulated:
            return float(np.mean(one_step_loss(controller, plant_of(log), steps, log.dt, limits_of(log))))
        return float(np.nanmean(offline_losses(controller, steps, log.episodes, log.dt)[0]))

    def validation_loss(self) -> float:
        """Mean validation loss relative to the nominal's on the same steps (1: no better)."""
        with torch.no_grad():
            return (
                float(step_losses(self.module, self.validation, self.target_map).mean())
                / self.validation.nominal
            )

    def _epoch(self) -> float:
        c, data = self.config, self.train
        order = torch.randperm(data.rows, generator=self.generator)
        total = 0.0
        for start in range(0, data.rows, c.batch_size):
            rows = order[start : start + c.batch_size]
            batch = Steps(data.phi[rows], data.u[rows], data.target[rows], data.nominal)
            objective = self._objective(batch)
            if not torch.isfinite(objective):
                raise TrainingDiverged(
                    f"the training loss became {float(objective)} in epoch {self.epoch + 1}; the last good "
                    f"checkpoint ({self.checkpoint}) is kept: lower lr or raise regularization"
                )
            self.optimizer.zero_grad()
            objective.backward()
            self.optimizer.step()
            total += float(objective.detach()) * len(rows)
        return total / data.rows

    def _save(self) -> None:
        state = {
            "epoch": self.epoch,
            "wall": self.wall,
            "cuts_since_best": self.cuts_since_best,
            "module": self.module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "generator": self.generator.get_state(),
            "best": self.best,
            "polished": self.polished,
            "polish_done": self.polish_done,
            "metrics_rows": self.epoch_rows,  # this epoch's rows, written again if a kill cut them
        }
        tmp = self.checkpoint.with_name("checkpoint.pt.tmp")
        with torch_write(tmp):
            torch.save(state, tmp)
        tmp.replace(self.checkpoint)

    def _restore(self) -> None:
        from learners.sac import CheckpointError

        try:
            state = torch.load(self.checkpoint, weights_only=False)
            self.module.load_state_dict(state["module"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.generator.set_state(state["generator"])
            self.epoch, self.wall = int(state["epoch"]), float(state["wall"])
            self.cuts_since_best, self.best = int(state["cuts_since_best"]), state["best"]
            self.polished, self.polish_done = state.get("polished"), bool(state.get("polish_done", False))
            self.epoch_rows = list(state.get("metrics_rows", []))
            if not (self.epoch >= 1 and 0 <= int(self.best["epoch"]) <= self.epoch and self.wall >= 0):
                raise ValueError(f"epoch {self.epoch}, best epoch {self.best['epoch']}")
        except Exception as err:  # torch and pickle raise their own kinds for a damaged file
            raise CheckpointError(
                f"cannot resume: the checkpoint {self.checkpoint} is damaged or missing "
                f"({type(err).__name__}); start a new run with --log and --out"
            ) from None

    @property
    def steps(self) -> int:
        """Adam's gradient steps so far (the learning curve's axis, as SAC's)."""
        return self.epoch * -(-self.train.rows // self.config.batch_size)

    def _done(self) -> bool:
        return self.epoch >= self.config.max_epochs or self.cuts_since_best >= 3

    def run(
        self, resume: bool = False, progress: bool = True, inputs: dict | None = None, overwrite: bool = False
    ) -> dict:
        """Train until early stopping (or ``max_epochs``), then export the best validation epoch;
        ``overwrite`` replaces another run in the folder."""
        if resume:
            if not self.checkpoint.is_file():
                raise FileNotFoundError(f"nothing to resume: no checkpoint in {self.run_dir.path}")
            self.run_dir.claim()
            self._restore()
            self.run_dir.resume_metrics("epoch", self.epoch, self.epoch_rows)
        else:
            self.run_dir.start("direct", overwrite)
            if inputs is not None:
                self.run_dir.write_json("inputs.json", inputs)
            self.run_dir.write_config(self.config)
            self._metrics(1.0, self.best["loss"], self.config.lr, first=True)
        self._train(progress)
        self._polish()
        return self.export()

    def _train(self, progress: bool) -> None:
        """Adam epochs until early stopping, each checkpointed (so a killed run resumes exactly)."""
        began = time.perf_counter() - self.wall
        bar = tqdm(
            total=self.config.max_epochs, initial=self.epoch, unit="epoch", disable=not progress,
            file=sys.stderr, mininterval=1,
        )  # fmt: skip
        with bar:
            while not self._done():
                self.module.train()
                train_loss = self._epoch()
                self.epoch += 1
                loss = self.validation_loss()
                lr_before = self.optimizer.param_groups[0]["lr"]
                self.scheduler.step(loss)
                if loss < self.best["loss"]:
                    self.best = {"epoch": self.epoch, "loss": loss, "state": self._state_dict()}
                    self.cuts_since_best = 0
                elif self.optimizer.param_groups[0]["lr"] < lr_before:
                    self.cuts_since_best += 1
                self.wall = time.perf_counter() - began
                self._metrics(train_loss, loss, lr_before)
                self._save()
                bar.update()
                bar.set_postfix(validation=f"{loss:.4f}× nominal")

    def _metrics(self, objective: float, validation: float, lr: float, first: bool = False) -> None:
        """One metrics.csv row: an epoch's (lr: the rate it ran at), or the polish's (lr: nan)."""
        row = {"epoch": self.epoch, "step": self.steps, "wall_seconds": round(self.wall, 3)}
        row |= {
            "train_objective": objective,
            "validation_loss": validation,
            "heldout_loss": self.heldout_loss(),
        }
        row = {**row, "lr": lr}
        same = self.epoch_rows and self.epoch_rows[-1]["epoch"] == self.epoch
        self.epoch_rows = [*self.epoch_rows, row] if same else [row]
        self.run_dir.append_metrics(row, first=first)

    def _objective(self, data: Steps) -> torch.Tensor:
        loss = step_losses(self.module, data, self.target_map).mean() / data.nominal
        return loss + self.config.regularization * self.module.penalty(data.phi)

    def _polish(self) -> None:
        """Full-batch L-BFGS from the best epoch. Adam's minibatches stall along directions of low
        curvature (correlated inputs such as sin β, V sin β, V² sin β: on a 40-episode E1 log the
        linear model stopped at 90 % of the held-out gap); the polished weights are kept only where
        they validate better. Deterministic, so a resumed run polishes the same way."""
        if self.config.polish_iterations == 0 or self.polish_done:
            return
        began = time.perf_counter()
        adam = self._state_dict()  # what a resumed run continues from
        self.module.load_state_dict(self.best["state"])
        optimizer = torch.optim.LBFGS(
            self.module.parameters(), max_iter=self.config.polish_iterations, history_size=50,
            line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-15,
        )  # fmt: skip

        def closure() -> torch.Tensor:
            optimizer.zero_grad()
            objective = self._objective(self.train)
            objective.backward()
            return objective

        optimizer.step(closure)
        loss = self.validation_loss()
        self.wall += time.perf_counter() - began
        with torch.no_grad():
            objective = float(self._objective(self.train))
        self._metrics(objective, loss, float("nan"))
        if np.isfinite(loss) and loss < self.best["loss"]:
            self.polished = {"loss": loss, "state": self._state_dict()}
        self.module.load_state_dict(adam)
        self.polish_done = True
        self._save()

    def exported_state(self) -> tuple[dict, float]:
        """The weights the export writes and their validation loss: the polished ones where they
        validated better than the best epoch's."""
        if self.polished is not None and self.polished["loss"] < self.best["loss"]:
            return self.polished["state"], self.polished["loss"]
        return self.best["state"], self.best["loss"]

    def export(self) -> dict:
        """Write the best epoch's correction (TorchScript policy.pt and ONNX policy.onnx, with
        correction.json and correction-onnx.json naming them); return what the run did."""
        state, loss = self.exported_state()
        self.module.load_state_dict(state)
        module = ExportedCorrection(self.module).eval()
        names = list(feature_names(self.config))
        export_torchscript(module, len(names), self.run_dir.path / "policy.pt")
        export_onnx(module, len(names), self.run_dir.path / "policy.onnx")
        for name, policy in (("correction.json", "policy.pt"), ("correction-onnx.json", "policy.onnx")):
            spec = {
                "kind": "structured-policy",
                "features": names,
                "policy": policy,
                "action_scale": [1.0] * 6,
                "fitted_for": fitted_for(self.log),
                "coverage": self.coverage.to_json(),
            }
            self.run_dir.write_json(name, spec)
        with torch.no_grad():
            min_det = self.module.min_det(self.train.phi)
        return {
            "epochs": self.epoch,
            "selected_epoch": int(self.best["epoch"]),
            "polished": state is not self.best["state"],
            "validation_loss_vs_nominal": float(loss),
            "wall_seconds": self.wall,
            "train_rows": self.train.rows,
            "validation_rows": self.validation.rows,
            "min_det_ratio": min_det,
        }


class ExportedCorrection(nn.Module):
    """float32 features → float32 (Δβ, Δα): the trained module in float64 inside, for precision."""

    def __init__(self, module: ForwardCorrection) -> None:
        super().__init__()
        self.module = module

    def forward(self, phi: torch.Tensor) -> torch.Tensor:
        return self.module(phi.double()).float()
