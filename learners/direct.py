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
continues exactly. The export is the inverse law as a torch.export program
and an ONNX model (a ``structured-policy`` correction: features → (Δβ, Δα)).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import torch
from tqdm import tqdm

from collectors.control.coverage import Coverage, data_coverage
from collectors.plants.registry import plant_kind
from learners.direct_export import ExportedCorrection
from learners.direct_model import (
    FRAME,
    DirectConfig,
    DiskSteps,
    ForwardCorrection,
    Steps,
    TrainingDiverged,
    feature_names,
    residual_scale,
    resolved,
    step_losses,
    target_map,
    tensors,
)
from learners.evaluate import controller_of, fitted_for, model_of, split_episodes, split_steps
from learners.export import export_onnx, export_program, torch_write
from learners.learner_folder import RunDir
from learners.offline import AT_BOUND, SATURATION_LIMIT
from lfbl_data import Log
from lfbl_data.errors import LfblError

CURVE_ROWS = 100_000
"""The learning curve's held-out loss (metrics.csv, every epoch) replays at most this many held-out
steps (whole episodes, seeded); the evaluation scores every one."""


def curve_steps(heldout: pl.DataFrame, seed: int) -> pl.DataFrame:
    """The held-out steps the learning curve replays: all, or whole episodes up to :data:`CURVE_ROWS`."""
    if heldout.height <= CURVE_ROWS:
        return heldout
    episodes = heldout["episode"].unique().sort().to_numpy()
    order = np.random.default_rng(seed).permutation(episodes)
    counts = heldout.group_by("episode").len().to_dict(as_series=False)
    size = dict(zip(counts["episode"], counts["len"], strict=True))
    kept = order[: max(1, int(np.searchsorted(np.cumsum([size[e] for e in order]), CURVE_ROWS)))]
    return heldout.filter(pl.col("episode").is_in(kept.tolist()))


@dataclass
class DirectData:
    """The steps a direct run trains, validates and is scored on."""

    train: Steps | DiskSteps
    validation: Steps
    heldout_steps: pl.DataFrame
    coverage: Coverage


def in_memory_data(config: DirectConfig, log: Log) -> DirectData:
    """The held-out episodes split from ``log``, the validation episodes from the rest, as tensors."""
    train, heldout = split_episodes(log, config.holdout, config.split_seed)
    fit, validation = split_steps(train, config.validation, config.seed + 1)
    names = feature_names(config)
    return DirectData(
        tensors(fit, log.episodes, log.dt, names, config.target),
        tensors(validation, log.episodes, log.dt, names, config.target),
        heldout,
        data_coverage(train),
    )


class DirectTrainer:
    """One direct-LFBL run in one folder; :meth:`run` trains from epoch 0 or from the checkpoint."""

    def __init__(self, config: DirectConfig, log: Log, out: Path, data: DirectData | None = None) -> None:
        """``data``: the steps prepared elsewhere (a log read a file at a time: ``log`` then holds the
        held-out steps only); by default split from ``log``."""
        self.config = config = resolved(config, log)
        self.log = log
        self.run_dir = RunDir(out)
        self.checkpoint = self.run_dir.path / "checkpoint.pt"
        data = data or in_memory_data(config, log)
        self.train, self.validation, self.heldout_steps = data.train, data.validation, data.heldout_steps
        self.coverage = data.coverage
        self.curve_steps = curve_steps(self.heldout_steps, config.split_seed)
        self.sample = self.train.sample(config.polish_rows, config.seed + 2)
        """the training steps the polish fits and the scales are set on (all of them on a small log)"""
        if self.train.rows < 10 or self.validation.rows < 1:
            raise LfblError(
                f"the log has {self.train.rows} usable training and {self.validation.rows} validation steps "
                "(steps above the speed guard with a successor): collect more or longer episodes"
            )
        self.target_map = target_map(config.target, log.dt)
        z = self.sample.phi[:, len(FRAME) :].numpy()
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
        self.module.b_scale.copy_(torch.as_tensor(residual_scale(self.module, self.sample, self.target_map)))
        with torch.no_grad():  # the nominal controller's loss: the v it implies for the applied u
            for rows in (self.sample, self.validation):
                rows.nominal = float(step_losses(self.module, rows, self.target_map).mean())
        self.train.nominal = self.sample.nominal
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
        steps, log = self.curve_steps, self.log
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
        c = self.config
        data = self.train.epoch(self.epoch, c.epoch_rows, self.generator, c.seed)
        total = 0.0
        for start in range(0, data.rows, c.batch_size):
            rows = slice(start, start + c.batch_size)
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
            total += float(objective.detach()) * len(batch.u)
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
            "provenance": self._provenance(),
        }
        tmp = self.checkpoint.with_name("checkpoint.pt.tmp")
        with torch_write(tmp):
            torch.save(state, tmp)
        tmp.replace(self.checkpoint)

    def _provenance(self) -> dict:
        from learners.learner_folder import provenance

        return provenance(self.run_dir.path, self.config, may_change=("max_epochs",))

    def _check_provenance(self, state: dict) -> None:
        from learners.learner_folder import foreign_checkpoint
        from learners.sac import CheckpointError

        if why := foreign_checkpoint(state.get("provenance"), self._provenance(), self.checkpoint):
            raise CheckpointError(why)

    def _restore(self) -> None:
        from learners.sac import CheckpointError

        try:
            state = torch.load(self.checkpoint, weights_only=False)
        except Exception as err:  # torch and pickle raise their own kinds for a damaged file
            raise CheckpointError(
                f"cannot resume: the checkpoint {self.checkpoint} is damaged or missing "
                f"({type(err).__name__}); start a new run with --log and --out"
            ) from None
        self._check_provenance(state if isinstance(state, dict) else {})
        try:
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
        return self.epoch * -(-min(self.train.rows, self.config.epoch_rows) // self.config.batch_size)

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
            self.run_dir.write_config(self.config)  # the settings it goes on with
        else:
            self.run_dir.start("direct", overwrite)
            if inputs is not None:
                self.run_dir.write_json("inputs.json", inputs)
            self.run_dir.write_config(self.config)
            self._metrics(1.0, self.best["loss"], self.config.lr, first=True)
        self._train(progress)
        self._polish(progress)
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
                bar.set_postfix(validation=f"{loss:.4g}× nominal")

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

    def _polish(self, progress: bool) -> None:
        """Full-batch L-BFGS from the best epoch. Adam's minibatches stall along directions of low
        curvature (correlated inputs such as sin β, V sin β, V² sin β: on a 40-episode E1 log the
        linear model stopped at 90 % of the held-out gap); the polished weights are kept only where
        they validate better. Deterministic, so a resumed run polishes the same way."""
        if self.config.polish_iterations == 0 or self.polish_done:
            return
        began = time.perf_counter()
        adam = self._state_dict()  # what a resumed run continues from
        self.module.load_state_dict(self.best["state"])
        epoch_at_bound = self._at_bound()
        optimizer = torch.optim.LBFGS(
            self.module.parameters(), max_iter=self.config.polish_iterations, history_size=50,
            line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-15,
        )  # fmt: skip

        rows = self.sample
        bar = tqdm(
            total=optimizer.param_groups[0]["max_eval"], unit="pass", disable=not progress, file=sys.stderr,
            desc=f"L-BFGS polish on {rows.rows:,} steps", mininterval=1,
        )  # fmt: skip

        def closure() -> torch.Tensor:
            optimizer.zero_grad()
            objective = self._objective(rows)
            objective.backward()
            bar.update()
            return objective

        with bar:
            optimizer.step(closure)
        loss = self.validation_loss()
        self.wall += time.perf_counter() - began
        with torch.no_grad():
            objective = float(self._objective(rows))
        self._metrics(objective, loss, float("nan"))
        if np.isfinite(loss) and loss < self.best["loss"]:
            self.polished = {
                "loss": loss, "state": self._state_dict(), "at_bound": self._at_bound(),
                "epoch_at_bound": epoch_at_bound,
            }  # fmt: skip
        self.module.load_state_dict(adam)
        self.polish_done = True
        self._save()

    def _at_bound(self) -> float:
        """The share of the polish's steps on which the module's law sits at its gain bound."""
        with torch.no_grad():
            return self.module.at_bound(self.sample.phi, AT_BOUND)

    def polish_onto_bound(self) -> bool:
        """Whether the polish put a law that was off its gain bound onto it (on
        :data:`learners.offline.SATURATION_LIMIT` of the steps or more). A noisy log's full-batch
        one-step optimum can lie at the bound: on the tyre car every law polished onto it lost the car
        where its best epoch's law, off it, lapped (docs/experiments/tyres.md)."""
        polished = self.polished or {}
        return polished.get("at_bound", 0.0) >= SATURATION_LIMIT > polished.get("epoch_at_bound", 0.0)

    def exported_state(self) -> tuple[dict, float]:
        """The weights the export writes and their validation loss: the polished ones where they
        validated better than the best epoch's, unless the polish put the law onto its gain bound."""
        better = self.polished is not None and self.polished["loss"] < self.best["loss"]
        if better and not self.polish_onto_bound():
            return self.polished["state"], self.polished["loss"]
        return self.best["state"], self.best["loss"]

    def gain_bound(self) -> dict:
        """The largest input gain the law may have against the nominal's, e^gain_range (none when the
        gains are the nominal's): ``lfbl-learn choose`` reads how often the law sits there."""
        if self.config.gains == "nominal":
            return {}
        return {"gain_bound": math.exp(self.config.gain_range)}

    def export(self) -> dict:
        """Write the best epoch's correction (torch.export policy.pt2 and ONNX policy.onnx, with
        correction.json and correction-onnx.json naming them); return what the run did."""
        state, loss = self.exported_state()
        self.module.load_state_dict(state)
        module = ExportedCorrection(self.module).eval()
        names = list(feature_names(self.config))
        export_program(module, len(names), self.run_dir.path / "policy.pt2")
        export_onnx(module, len(names), self.run_dir.path / "policy.onnx")
        for name, policy in (("correction.json", "policy.pt2"), ("correction-onnx.json", "policy.onnx")):
            spec = {
                "kind": "structured-policy",
                "features": names,
                "policy": policy,
                "action_scale": [1.0] * 6,
                "fitted_for": fitted_for(self.log),
                "coverage": self.coverage.to_json(),
                **self.gain_bound(),
            }
            self.run_dir.write_json(name, spec)
        with torch.no_grad():
            min_det = self.module.min_det(self.sample.phi)
        return {
            "epochs": self.epoch,
            "selected_epoch": int(self.best["epoch"]),
            "polished": state is not self.best["state"],
            "polish_onto_bound": self.polish_onto_bound(),
            "validation_loss_vs_nominal": float(loss),
            "wall_seconds": self.wall,
            "train_rows": self.train.rows,
            "validation_rows": self.validation.rows,
            "min_det_ratio": min_det,
        }
