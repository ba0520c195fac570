"""Soft actor-critic on the LFBL problem, offline from a log or online on the plant, with d3rlpy.

d3rlpy supplies the algorithm (networks, losses, optimizers: ``SAC.update``); the loop is written
out here (rather than ``fit``/``fit_online``) for what d3rlpy does not do: stop on a non-finite loss
or weight (d3rlpy has no NaN check, and under ``python -O`` trains on with NaN), checkpoint
*everything* a resumed run needs to take the same next update as an uninterrupted one (networks and
optimizers with d3rlpy's ``save_model``, the step counter, the torch RNG and the minibatch sampler's
state, online also the replay buffer and the env), and sample minibatches in one vectorized draw
(:mod:`learners.buffer`).

Output folder: ``config.toml``, ``metrics.csv`` (step, wall time, losses, held-out LFBL loss),
``checkpoints/latest/`` (replaced atomically, so a crash keeps the last good one), ``policy.pt2`` (the
actor's mean action as a torch.export program; ``policy.onnx`` the same as ONNX) and
``correction.json`` for ``lfbl-collect --controller``.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from collectors.control.corrections import PolicyResidual, PolicyStructured, with_correction
from collectors.control.coverage import data_coverage
from collectors.control.features import correction_state, features
from collectors.plants.registry import plant_kind
from learners.buffer import TransitionBuffer
from learners.evaluate import (
    controller_of,
    fitted_for,
    limits_of,
    model_of,
    one_step_loss,
    plant_of,
    simulated,
    split_episodes,
    split_steps,
)
from learners.export import SACActor, export_onnx, export_program, torch_write
from learners.learner_folder import RunDir, foreign_checkpoint, provenance
from learners.offline import offline_losses
from learners.problem import (
    LFBLEnv,
    check_finite_arrays,
    e1_plan,
    observation_features,
    residual_transitions,
    resolved_problem,
)
from learners.quiet_d3rlpy import d3rlpy
from learners.sac_config import RESUMABLE_SETTINGS, SACConfig, make_algo
from lfbl_data import Log
from lfbl_data.errors import LfblError
from lfbl_data.files import naming, write_text
from lfbl_data.schema import columns

LOSSES = ("critic_loss", "actor_loss", "temp", "temp_loss")
"""What d3rlpy's SAC.update reports, in metrics.csv's column order."""


class TrainingDiverged(LfblError):
    """A loss or weight became NaN or inf; the last good checkpoint is kept."""


def _finite(metrics: dict[str, float]) -> str | None:
    for name, value in metrics.items():
        if not np.isfinite(value):
            return name
    return None


def _weights_finite(algo: d3rlpy.algos.SAC) -> bool:
    return all(torch.isfinite(p).all() for p in algo.impl.modules.policy.parameters()) and all(
        torch.isfinite(p).all() for q in algo.impl.modules.q_funcs for p in q.parameters()
    )


def _sample(steps, count: int, seed: int):
    """At most ``count`` rows of ``steps``, drawn with ``seed``, in their order."""
    pick = np.random.default_rng(seed).choice(steps.height, size=min(count, steps.height), replace=False)
    return steps[np.sort(pick)]


class CheckpointError(LfblError):
    """A checkpoint that cannot be resumed from (a file damaged, missing or of another run)."""


class Trainer:
    """One SAC run in one folder; :meth:`run` trains from step 0 or from the folder's checkpoint."""

    def __init__(self, config: SACConfig, log: Log, out: Path, split: tuple | None = None) -> None:
        """``split``: (training steps, held-out steps) drawn elsewhere (from a log read a file at a
        time); by default split from ``log``."""
        self.config = config
        self.log = log
        self.run_dir = RunDir(out)
        self.checkpoint = self.run_dir.path / "checkpoints" / "latest"
        self.train_steps, heldout = split or split_episodes(log, config.holdout, config.split_seed)
        self.coverage = data_coverage(self.train_steps)
        recorded = plant_kind(log.plant_kind).evaluation == "offline"
        problem = resolved_problem(config.problem, recorded, self.train_steps, log.episodes, log.dt)
        self.config = config = dataclasses.replace(config, problem=problem)
        self.heldout_steps = heldout
        """every held-out step (the offline scores need each step's successor)"""
        self.validation_steps = self.train_steps
        """the steps the best policy is selected on (every step, as heldout_steps)"""
        if config.select != "last" and self.train_steps["episode"].n_unique() > 1:
            self.train_steps, self.validation_steps = split_steps(
                self.train_steps, config.validation, config.seed
            )
        self.heldout = _sample(heldout, config.eval_states, config.seed)
        self.validation = _sample(self.validation_steps, config.eval_states, config.seed + 1)
        self.best = {"step": -1, "loss": float("inf")}
        # One fixed observation scaler from the log's states serves offline and online alike, and
        # is the same again on resume.
        x = correction_state(self.train_steps)
        v = self.train_steps.select(columns("v")).to_numpy()
        phi = features(observation_features(self.config.problem), x, v)
        std = phi.std(axis=0)
        std[std < 1e-8] = 1.0
        self.algo = make_algo(self.config, phi.mean(axis=0), std)
        self.env: LFBLEnv | None = None
        self.step = 0
        self.wall = 0.0
        self.step_rows: list[dict] = []
        """the metrics.csv rows of the current step (a checkpoint keeps them)"""

    # -- set-up -----------------------------------------------------------------------------------
    def _offline_buffer(self) -> TransitionBuffer:
        if self.config.problem.framing != "residual":
            raise LfblError('offline SAC learns the residual framing only (set problem.framing="residual")')
        problem = self.config.problem
        relabel = problem.relabel
        if relabel is None:
            relabel = 0.0 if plant_kind(self.log.plant_kind).evaluation != "offline" else 1.0
        arrays = residual_transitions(
            self.train_steps,
            self.log.episodes,
            model_of(self.log),
            self.log.dt,
            problem,
            relabel,
            self.config.seed,
        )
        check_finite_arrays(arrays)
        return TransitionBuffer.from_arrays(arrays, seed=self.config.seed)

    def _online_env(self) -> LFBLEnv:
        if not simulated(self.log):
            raise LfblError(
                "online SAC runs on the simulated bicycle; for CarRacing learn offline from stack logs "
                "(--mode offline) and collect again with the result"
            )
        problem = self.config.problem
        plan = start = None
        if problem.reward == "tracking":
            from collectors.collection.tasks import E1

            task = E1.task
            start = np.asarray(task.start)
            plan = e1_plan(self.log.dt, problem.episode_steps, start, task.goal_xi())
        return LFBLEnv(
            plant_of(self.log),
            model_of(self.log),
            problem,
            self.log.dt,
            plan=plan,
            start=start,
            limits=limits_of(self.log),
            controller=controller_of(self.log),
        )

    def _seed_everything(self) -> None:
        torch.manual_seed(self.config.seed)  # SAC's action sampling and network initialization

    # -- checkpoints ------------------------------------------------------------------------------
    def _save(self) -> None:
        if not _weights_finite(self.algo):
            raise TrainingDiverged(
                f"a network weight is NaN or inf at step {self.step}; the last good checkpoint "
                f"({self.checkpoint}) is kept"
            )
        tmp = self.checkpoint.with_name("incoming")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        with torch_write(tmp):
            self.algo.save_model(str(tmp / "model.pt"))
            torch.save({"torch": torch.get_rng_state()}, tmp / "rng.pt")
        self.buffer.save(tmp / "buffer.npz", contents=self.env is not None)
        state = {
            "step": self.step,
            "grad_step": self.algo.grad_step,
            "wall_seconds": self.wall,
            "best": self.best,
            # this step's metrics.csv row, which a resumed run writes again if a kill cut it
            "metrics_rows": [r for r in self.step_rows if r["step"] == self.step],
            "provenance": provenance(self.run_dir.path, self.config, RESUMABLE_SETTINGS),
        }
        if self.env is not None:
            with naming(tmp / "env.pkl"), open(tmp / "env.pkl", "wb") as f:
                pickle.dump({"env": self.env, "obs": self.obs}, f)
        write_text(tmp / "state.json", json.dumps(state))
        old = self.checkpoint.with_name("previous")
        shutil.rmtree(old, ignore_errors=True)
        if self.checkpoint.exists():
            self.checkpoint.rename(old)
        tmp.rename(self.checkpoint)
        shutil.rmtree(old, ignore_errors=True)

    def _restore(self) -> None:
        """Load the checkpoint; a damaged file, or another run's, is a :class:`CheckpointError`
        naming it."""
        steps = {
            "state.json": lambda p: self._restore_state(json.loads(p.read_text())),
            "model.pt": lambda p: self.algo.load_model(str(p)),
            "rng.pt": lambda p: torch.set_rng_state(torch.load(p)["torch"]),
            "buffer.npz": lambda p: self.buffer.load(p),
        }
        if self.env is not None:
            steps["env.pkl"] = self._restore_env
        for name, restore in steps.items():
            path = self.checkpoint / name
            try:
                restore(path)
            except CheckpointError:  # another run's checkpoint (state.json, read first, says so)
                raise
            except Exception as err:  # torch, numpy, zipfile and pickle each raise their own kinds
                raise CheckpointError(
                    f"cannot resume: the checkpoint file {path} is damaged or missing "
                    f"({type(err).__name__}); start a new run with --log and --out"
                ) from None

    def _restore_state(self, state: dict) -> None:
        here = provenance(self.run_dir.path, self.config, RESUMABLE_SETTINGS)
        if why := foreign_checkpoint(state.get("provenance"), here, self.checkpoint):
            raise CheckpointError(why)
        self.step, self.wall = int(state["step"]), float(state["wall_seconds"])
        best = state.get("best", {"step": -1, "loss": float("inf")})  # runs from before selection
        self.best = {"step": int(best["step"]), "loss": float(best["loss"])}
        self.step_rows = list(state.get("metrics_rows", []))
        grad_step = int(state["grad_step"])
        # a checkpoint is written after a step, never before the first: anything else is damage
        if not (1 <= self.step and 0 <= grad_step <= self.step and self.best["step"] <= self.step):
            raise ValueError(f"step {self.step}, grad_step {grad_step}, best step {self.best['step']}")
        if not (np.isfinite(self.wall) and self.wall >= 0):
            raise ValueError(f"wall_seconds {self.wall}")
        self.algo.set_grad_step(grad_step)

    def _restore_env(self, path: Path) -> None:
        with open(path, "rb") as f:
            saved = pickle.load(f)
        self.env, self.obs = saved["env"], saved["obs"]

    # -- the loop ---------------------------------------------------------------------------------
    def _prepare(self, resume: bool, inputs: dict | None, overwrite: bool = False) -> None:
        """The buffer (offline: from the log; online: empty, with the env), the networks, and either the
        checkpoint's state (resume) or a new run's first files."""
        c = self.config
        if resume and not (self.checkpoint / "state.json").is_file():
            raise FileNotFoundError(f"nothing to resume: no checkpoint in {self.checkpoint}")
        if resume:
            self.run_dir.claim()  # before its checkpoint is read: no other command may write it now
        self._seed_everything()
        if c.mode == "offline":
            self.buffer = self._offline_buffer()
            action_size = self.buffer.data["actions"].shape[1]
        else:
            self.env = self._online_env()
            action_size = self.env.action_space.shape[0]
            self.buffer = TransitionBuffer(
                self.env.observation_space.shape[0], action_size, c.buffer_size, seed=c.seed
            )
            self.obs, _ = self.env.reset(seed=c.seed)
            self.env.action_space.seed(c.seed)  # the random start steps' actions
        self.algo.create_impl((self.buffer.data["observations"].shape[1],), action_size)
        if resume:
            self._restore()
            self.run_dir.resume_metrics("step", self.step, self.step_rows)
            self.run_dir.write_config(c)  # the settings it goes on with (--steps may be new)
        else:
            self.run_dir.start("sac", overwrite)
            if inputs is not None:
                self.run_dir.write_json("inputs.json", inputs)
            self.run_dir.write_config(c)
            row = {"step": 0, "wall_seconds": 0.0, **dict.fromkeys(LOSSES, float("nan"))}
            self.step_rows = [self._evaluate(row)]
            self.run_dir.append_metrics(self.step_rows[0], first=True)

    def run(
        self,
        resume: bool = False,
        progress: bool = True,
        inputs: dict | None = None,
        on_evaluation: Callable[[dict], object] | None = None,
        overwrite: bool = False,
    ) -> dict:
        """Train to ``config.steps``; a new run writes ``inputs`` (what it learns from) as inputs.json
        once its set-up has succeeded, so a refused run leaves no folder behind. ``on_evaluation``
        gets each evaluation's metrics.csv row as training goes (a sweep reports them to Ray Tune)."""
        c = self.config
        self._prepare(resume, inputs, overwrite)
        began = time.perf_counter() - self.wall
        metrics: dict[str, float] = {}
        bar = tqdm(
            total=c.steps,
            initial=self.step,
            unit="step",
            disable=not progress,
            file=sys.stderr,
            mininterval=1,
        )
        with bar:  # closed before an error is reported
            while self.step < c.steps:
                if self.env is not None:
                    self._act()
                    if self.step < c.random_steps:
                        self.step += 1
                        bar.update()
                        continue
                batch = self.buffer.sample(c.batch_size)
                metrics = self.algo.update(batch)
                self.step += 1
                bar.update()
                bad = _finite(metrics)
                if bad is not None:
                    raise TrainingDiverged(
                        f"{bad} became {metrics[bad]} at step {self.step}; the last good checkpoint "
                        f"({self.checkpoint}) is kept"
                    )
                self.wall = time.perf_counter() - began
                if self.step % c.eval_every == 0 or self.step == c.steps:
                    row = {
                        "step": self.step,
                        "wall_seconds": round(self.wall, 3),
                        **{k: metrics[k] for k in LOSSES},
                    }
                    self.step_rows = [self._evaluate(row)]
                    self.run_dir.append_metrics(self.step_rows[0])
                    if on_evaluation is not None:
                        on_evaluation(row)
                    if np.isfinite(row["heldout_loss"]):
                        bar.set_postfix(heldout_loss=f"{row['heldout_loss']:.2e}")
                if self.step % c.checkpoint_every == 0 or self.step == c.steps:
                    self._save()
        return self.export()

    def _evaluate(self, row: dict) -> dict:
        """``row`` with the held-out and validation losses; keeps the policy of the best validation
        loss so far in checkpoints/best/ (select = best)."""
        row["heldout_loss"] = self.heldout_loss()
        if self.config.select != "last":
            row["validation_loss"] = self.validation_loss()
            if np.isfinite(row["validation_loss"]) and row["validation_loss"] < self.best["loss"]:
                self.best = {"step": self.step, "loss": row["validation_loss"]}
                self.best_model.parent.mkdir(parents=True, exist_ok=True)
                with torch_write(self.best_model):
                    self.algo.save_model(str(self.best_model))
        return row

    @property
    def best_model(self) -> Path:
        return self.run_dir.path / "checkpoints" / "best" / "model.pt"

    def _act(self) -> None:
        c = self.config
        if self.step < c.random_steps:
            action = self.env.action_space.sample()
        else:
            action = self.algo.sample_action(self.obs[None])[0]
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        self.buffer.add(self.obs, action, reward, next_obs, terminated)
        if terminated or truncated:
            next_obs, _ = self.env.reset()
        self.obs = next_obs

    def heldout_loss(self) -> float:
        """Mean one-step LFBL loss of the current policy from the held-out states: replayed on the
        log's plant, or offline on the held-out logged steps where it is not simulated."""
        return self._loss(self.heldout, self.heldout_steps)

    def validation_loss(self) -> float:
        """The same on the validation steps, which select the exported policy."""
        return self._loss(self.validation, self.validation_steps)

    def nominal_validation_loss(self) -> float:
        """The nominal model's loss (no correction) on the validation steps: what an exported policy
        must beat (select = best)."""
        nominal = with_correction(model_of(self.log), controller_of(self.log), None)
        return self._controller_loss(nominal, self.validation, self.validation_steps)

    def _loss(self, sample, every) -> float:
        problem = self.config.problem
        if problem.framing == "residual":
            correction = PolicyResidual(
                observation_features(problem), self.algo.predict, problem.residual_scale
            )
        else:
            scale = [problem.structured_scale] * 6
            correction = PolicyStructured(observation_features(problem), self.algo.predict, scale)
        controller = with_correction(model_of(self.log), controller_of(self.log), correction)
        return self._controller_loss(controller, sample, every)

    def _controller_loss(self, controller, sample, every) -> float:
        if not simulated(self.log):
            loss, _ = offline_losses(controller, every, self.log.episodes, self.log.dt)
            return float(np.nanmean(loss))
        loss = one_step_loss(controller, plant_of(self.log), sample, self.log.dt, limits_of(self.log))
        return float(np.mean(loss))

    def export(self) -> dict:
        """Write the policy (the best one, with select = best) as policy.pt2 (torch.export) and
        policy.onnx, with correction.json and correction-onnx.json naming them; return the final
        numbers."""
        problem = self.config.problem
        selected = self.step
        if self.config.select != "last" and self.best["step"] >= 0:
            try:
                self.algo.load_model(str(self.best_model))
            except Exception as err:  # torch raises its own kinds for a damaged file
                raise CheckpointError(
                    f"the best policy {self.best_model} is damaged ({type(err).__name__}); train again"
                ) from None
            selected = self.best["step"]
        names = list(observation_features(problem))
        actor = SACActor(self.algo)  # a CPU copy: the collectors load it on any machine
        export_program(actor, len(names), self.run_dir.path / "policy.pt2")
        export_onnx(actor, len(names), self.run_dir.path / "policy.onnx")
        structured = problem.framing == "structured"
        scale = [problem.structured_scale] * 6 if structured else list(problem.residual_scale)
        kind = "structured-policy" if structured else "residual-policy"
        # select = best: no policy beat the nominal model on validation (best-step and last export theirs)
        fallback = self.config.select == "best" and not self.best["loss"] < self.nominal_validation_loss()
        for name, policy in (("correction.json", "policy.pt2"), ("correction-onnx.json", "policy.onnx")):
            spec = {"kind": kind, "features": names, "policy": policy, "action_scale": scale}
            spec = NOMINAL_CORRECTION if fallback else {**spec, "coverage": self.coverage.to_json()}
            self.run_dir.write_json(name, {**spec, "fitted_for": fitted_for(self.log)})
        result = {"steps": self.step, "selected_step": selected, "wall_seconds": self.wall}
        if fallback:
            nominal = self.nominal_validation_loss()
            ratio = self.best["loss"] / nominal if nominal > 0 else float("inf")
            result |= {"exported": "nominal", "best_validation_vs_nominal": ratio}
        return {**result, "heldout_loss": self.heldout_loss()}


NOMINAL_CORRECTION = {
    "kind": "structured-linear",
    "features": ["one"],
    "offset": [[0.0], [0.0]],
    "gain": [[[0.0], [0.0]], [[0.0], [0.0]]],
}
"""The zero correction: the nominal model itself, exported where no SAC policy beat it."""
