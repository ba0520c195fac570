"""``lfbl-learn sac``'s settings and the d3rlpy SAC they build: the config, its presets, the device."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch

from learners.problem import (
    ProblemConfig,
)
from learners.quiet_d3rlpy import d3rlpy
from lfbl_data.config import ConfigError, Domain


@dataclass(frozen=True)
class SACConfig:
    """``lfbl-learn sac``: the algorithm's settings and the problem it learns (``--preset paper``
    loads learners/presets/paper.toml, the paper's own settings, under --config and --set)."""

    mode: Literal["offline", "online"] = "offline"
    """offline: learn from the log's transitions; online: learn on the simulated plant"""
    steps: Annotated[int, Domain(ge=1, le=100_000_000)] = 5000
    """gradient steps (online: also environment steps)"""
    batch_size: Annotated[int, Domain(ge=1, le=1_000_000)] = 256
    actor_learning_rate: Annotated[float, Domain(gt=0, le=1)] = 3e-4
    critic_learning_rate: Annotated[float, Domain(gt=0, le=1)] = 3e-4
    temp_learning_rate: Annotated[float, Domain(ge=0, le=1)] = 3e-4
    """0 keeps the entropy weight fixed at initial_temperature"""
    initial_temperature: Annotated[float, Domain(gt=0, le=1e6)] = 0.1
    gamma: Annotated[float, Domain(ge=0, lt=1)] = 0.0
    """discount; 0 is natural for the one-step LFBL reward"""
    hidden_units: Annotated[tuple[int, ...], Domain(min_length=1, ge=1, le=100_000)] = (256, 256)
    """actor and critic MLP sizes (d3rlpy's default; 64×64 updates twice as fast but places the
    correction less precisely: docs/experiments/e1-learners.md)"""
    random_steps: Annotated[int, Domain(ge=0)] = 1000
    """online: uniform random actions before the first update"""
    buffer_size: Annotated[int, Domain(ge=1, le=100_000_000)] = 1_000_000
    """online: replay buffer capacity"""
    eval_every: Annotated[int, Domain(ge=1)] = 500
    """steps between held-out evaluations (a metrics.csv row)"""
    checkpoint_every: Annotated[int, Domain(ge=1)] = 1000
    holdout: Annotated[float, Domain(gt=0, lt=1)] = 0.2
    """fraction of the log's episodes held out for evaluation"""
    split_seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """seed of the held-out split of the log's episodes, apart from ``seed`` so that every learner of a
    run (any seed) is scored on the same held-out episodes; change it to see another split"""
    eval_states: Annotated[int, Domain(ge=1)] = 4000
    """held-out states scored per evaluation while training (the learning curve; the final scores in
    evaluation.json use every held-out state)"""
    select: Literal["best", "best-step", "last"] = "best"
    """what is exported: best — the policy of the lowest validation loss among the evaluations
    (validation episodes are split off the training ones, never the held-out ones), or the nominal
    model (a zero correction, with a warning) where no policy beat it there; best-step — that policy
    even if the nominal validates better; last — the final policy"""
    validation: Annotated[float, Domain(gt=0, lt=1)] = 0.1
    """fraction of the training episodes set aside to select the best policy on (select = best; a log
    of one training episode selects on its training states)"""
    seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    device: Literal["cpu", "cuda"] = "cpu"
    """where SAC trains: cpu, or cuda (the first GPU torch sees); the exported policy is a CPU file
    either way"""
    problem: ProblemConfig = ProblemConfig()

    def unread(self) -> list[str]:
        """The settings changed from their defaults that this mode and framing never read."""
        defaults = {f.name: f.default for f in fields(SACConfig)} | {
            f"problem.{f.name}": f.default for f in fields(ProblemConfig)
        }
        return [
            key
            for key, (switch, value) in READ_ONLY_UNDER.items()
            if _setting(self, switch) != value and _setting(self, key) != defaults[key]
        ]


RESUMABLE_SETTINGS = ("steps", "device")
"""What a resumed run may change (the rest is the run's, recorded in each checkpoint)."""

READ_ONLY_UNDER = {
    "random_steps": ("mode", "online"),
    "buffer_size": ("mode", "online"),
    "problem.v_max": ("mode", "online"),
    "problem.episode_steps": ("mode", "online"),
    "problem.relabel": ("mode", "offline"),
    "problem.residual_scale": ("problem.framing", "residual"),
    "problem.structured_scale": ("problem.framing", "structured"),
}
"""Settings one mode or framing alone reads: (the setting that decides, the value that reads it)."""


def refuse_unread(config: SACConfig) -> None:
    """Refuse a new run given settings its mode or framing never reads (checked where a run begins:
    the automatic settings a run resolves, and a resumed run's saved ones, are not the user's).

    Raises:
        ConfigError: naming the settings and the switch that reads them.
    """
    if unread := config.unread():
        switch, value = READ_ONLY_UNDER[unread[0]]
        them = "it" if len(unread) == 1 else "them"
        raise ConfigError(
            f"{', '.join(unread)}: read only with {switch} = {value!r}, so this run would be the same "
            f"without {them}: drop {them}, or set {switch} = {value!r}"
        )


def _setting(config: SACConfig, key: str):
    section, _, name = key.rpartition(".")
    return getattr(config.problem if section else config, name)


def make_algo(config: SACConfig, mean: np.ndarray, std: np.ndarray) -> d3rlpy.algos.SAC:
    """d3rlpy's SAC with observations standardized by the given (fixed) mean and std."""
    encoder = d3rlpy.models.encoders.VectorEncoderFactory(hidden_units=list(config.hidden_units))
    return d3rlpy.algos.SACConfig(
        batch_size=config.batch_size,
        gamma=config.gamma,
        actor_learning_rate=config.actor_learning_rate,
        critic_learning_rate=config.critic_learning_rate,
        temp_learning_rate=config.temp_learning_rate,
        initial_temperature=config.initial_temperature,
        actor_encoder_factory=encoder,
        critic_encoder_factory=encoder,
        observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(mean=mean, std=std),
    ).create(device=torch_device(config.device))


def torch_device(device: str) -> str:
    """d3rlpy's name of ``device``.

    Raises:
        ConfigError: cuda on a machine where torch sees no CUDA device.
    """
    if device == "cuda":
        if missing := cuda_missing():
            raise ConfigError(
                f"device = cuda, but {missing}: use --device cpu, or install a CUDA build of torch on a "
                "machine with a GPU"
            )
        return "cuda:0"
    return "cpu"


def cuda_missing() -> str:
    """Why torch cannot train on a GPU here ('' when it can)."""
    if torch.cuda.is_available():
        return ""
    build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
    return f"torch {torch.__version__} ({build}) sees no CUDA device here"


PRESETS = {"paper": Path(__file__).parent / "presets" / "paper.toml"}
