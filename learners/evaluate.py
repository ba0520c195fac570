"""How good a controller is: held-out one-step LFBL loss and the E1 open-loop tracking return.

Both use the simulated plant whose parameters the log's metadata records (the evaluator, never the
learner, sees the plant): the held-out loss replays one plant step from each held-out logged state
with the controller's input for the logged v; the E1 return rolls out the task's plan open loop.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from collectors.collection.bicycle import BicycleCollectConfig, make_policy
from collectors.collection.rollout import Episodes, SimulatedPlant, episode_seeds, rollout
from collectors.collection.tasks import E1, TaskFile
from collectors.control.controller import ControllerConfig, LinearizingController, clip_input
from collectors.plants.bicycle import BicycleParams, InputLimits, outputs, rk4_step
from collectors.plants.registry import plant_kind
from lfbl_data import Log
from lfbl_data.config import load_config
from lfbl_data.errors import LfblError
from lfbl_data.linear import step_loss, xi_from_outputs
from lfbl_data.schema import columns
from lfbl_data.splits import heldout_episodes
from lfbl_data.tracking import episode_return


def plant_of(log: Log) -> BicycleParams:
    """The plant the log was recorded on (from its ``lfbl.run`` metadata)."""
    if log.run.plant is None:
        raise LfblError(f"the log's plant ({log.plant_kind}) is not simulated here: it has no parameters")
    return BicycleParams(**log.run.plant)


def simulated(log: Log) -> bool:
    """Whether the log's plant is simulated here (the bicycle), so that a learner can be scored on
    held-out states and E1; other plants are scored offline on held-out logged steps
    (:mod:`learners.offline`), and CarRacing also by driving the stack."""
    return plant_kind(log.plant_kind).simulated


def model_of(log: Log) -> BicycleParams:
    """The nominal model the log's controller used."""
    return BicycleParams(**log.run.model)


def fitted_for(log: Log) -> dict:
    """The ``fitted_for`` record a learner writes into its correction.json: the log's plant kind and
    nominal model, which every command that loads the correction checks."""
    from collectors.control.fit_records import fit_record

    return fit_record(log.plant_kind, model_of(log))


def controller_of(log: Log) -> ControllerConfig:
    """The linearizing controller's settings the log was recorded with (defaults for older logs)."""
    return ControllerConfig(**log.run.controller)


def limits_of(log: Log) -> InputLimits:
    """The input limits the log was recorded with (defaults for older logs)."""
    return InputLimits(**log.run.limits)


def split_episodes(log: Log, holdout: float, seed: int) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(training steps, held-out steps): a seeded random ``holdout`` fraction of whole episodes, at
    least one on each side.

    Raises:
        LfblError: the log has too few episodes to hold any out.
    """
    return split_steps(log.steps, holdout, seed)


def _held_episodes(log: Log, folder: Path) -> set[int]:
    """The episodes a learner run held out, by its config.toml's ``holdout`` and ``seed`` (an
    ensemble's: those all its members held out)."""
    try:
        config = tomllib.loads((folder / "config.toml").read_text())
    except (OSError, tomllib.TOMLDecodeError):
        config = {}
    if isinstance(config.get("members"), list):
        sets = [_held_episodes(log, (folder / m).resolve()) for m in config["members"]]
        return set.intersection(*sets) if sets else set()
    seed = config.get("split_seed", config.get("seed", 0))  # runs before split_seed split by seed
    _, theirs = split_episodes(log, float(config.get("holdout", 0.2)), int(seed))
    return set(theirs["episode"].unique().to_list())


def common_heldout(log: Log, learners: dict[str, Path]) -> pl.DataFrame:
    """The steps every learner held out (each by its own config.toml's ``holdout`` and ``seed``), so
    that no controller is scored on states it was trained on; the default split without learners.
    ``learners`` maps names to correction files (their folders hold the config.toml)."""
    held: set[int] | None = None
    for correction in learners.values():
        episodes = _held_episodes(log, Path(correction).parent)
        held = episodes if held is None else held & episodes
    if held is None:
        return split_episodes(log, 0.2, seed=0)[1]
    if not held:
        raise LfblError(
            "the learners' held-out splits share no episode (different holdout or seed settings): "
            "score them in run folders of their own"
        )
    return log.steps.filter(pl.col("episode").is_in(sorted(held)))


def split_steps(steps: pl.DataFrame, fraction: float, seed: int) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(kept steps, set-aside steps) of a step frame: a seeded random ``fraction`` of its whole
    episodes set aside, at least one episode on each side (see :func:`split_episodes`)."""
    held = heldout_episodes(steps["episode"].unique().sort().to_numpy(), fraction, seed)
    is_held = pl.col("episode").is_in(held.tolist())
    return steps.filter(~is_held), steps.filter(is_held)


def one_step_loss(
    controller: LinearizingController,
    plant: BicycleParams,
    steps: pl.DataFrame,
    dt: float,
    limits: InputLimits | None = None,
) -> np.ndarray:
    """ℓ = ‖B̄v − H‖² of ``controller`` from each logged state x_k for its logged v_k, one plant step."""
    x = steps.select(columns("x")).to_numpy()
    v = steps.select(columns("v")).to_numpy()
    u, _ = clip_input(controller(x, v).u_cmd, x, limits or InputLimits(), controller.config.beta_max, dt)
    xi_next = xi_from_outputs(*outputs(rk4_step(x, u, plant, dt)))
    return step_loss(v, xi_from_outputs(*outputs(x)), xi_next, dt)


def gap_closed(value: float, nominal: float, oracle: float) -> float:
    """(value − nominal) / (oracle − nominal): 1 closes the nominal → oracle gap, > 1 beats the oracle."""
    return (value - nominal) / (oracle - nominal) + 0.0  # + 0.0: no "-0.0 %" for the nominal itself


@dataclass
class Comparison:
    """Nominal, learned and oracle controllers on the same held-out states and the same tasks (E1
    first, then any task files given)."""

    heldout_loss: dict[str, float]
    e1_return: dict[str, float]
    e1_final_error: dict[str, float]
    tasks: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    """task name → controller → {return, final_position_error}, for the tasks beyond E1"""
    heldout_gap_significant: bool = True
    """whether nominal and oracle held-out losses differ beyond the noise (:func:`gap_significant`)"""

    def gap_closed(self, metric: str = "e1_return") -> float:
        """(learned − nominal) / (oracle − nominal): 1 closes the gap, > 1 beats the oracle."""
        values = getattr(self, metric)
        return gap_closed(values["learned"], values["nominal"], values["oracle"])

    def as_dict(self) -> dict:
        tasks = {
            name: {
                **results,
                "gap_closed_return": gap_closed(
                    *(results[k]["return"] for k in ("learned", "nominal", "oracle"))
                ),
            }
            for name, results in self.tasks.items()
        }
        loss = self.heldout_loss
        note = heldout_gap_note(loss["nominal"], loss["oracle"], self.heldout_gap_significant)
        return {
            "heldout_loss": loss,
            "e1_return": self.e1_return,
            "e1_final_position_error": self.e1_final_error,
            "gap_closed_e1_return": self.gap_closed("e1_return"),
            "gap_closed_heldout_loss": None if note else self.gap_closed("heldout_loss"),
            "heldout_gap_significant": self.heldout_gap_significant,
            **({"heldout_gap_note": note} if note else {}),
            **({"tasks": tasks} if tasks else {}),
        }


MIN_RELATIVE_GAP = 0.1
"""A held-out gap closed is given only where the oracle's loss is at least this fraction below the
nominal's: nearer, it divides by a difference as small as what clipping and the speed guard add
(at low speed a learner "closed" 115–176 % of a 1–2 % gap while failing E1)."""


def heldout_gap_note(nominal: float, oracle: float, significant: bool) -> str:
    """Why the held-out loss's gap closed is not a meaningful figure ("" where it is)."""
    if not significant:
        return "n/a: the nominal and oracle losses differ within 2 standard errors over the held-out episodes"
    if not nominal - oracle >= MIN_RELATIVE_GAP * nominal:
        cut = 100 * (1 - oracle / nominal) if nominal else 0.0
        return (
            f"n/a: the oracle's loss is only {cut:.1f} % below the nominal's (under "
            f"{100 * MIN_RELATIVE_GAP:.0f} %), too small a gap to divide by; compare the losses themselves"
        )
    return ""


def task_episode(
    controller: LinearizingController, plant: BicycleParams, task: TaskFile = E1, policy: str = "planner"
) -> dict:
    """One noise-free episode of ``task`` (its plan, open loop by default): return and final error."""
    config = load_config(BicycleCollectConfig, overrides=[f'policy="{policy}"', "episodes=1"])
    config = dataclasses.replace(config, plant=plant, task=task.task, steps=task.steps)
    batch = rollout(
        SimulatedPlant(plant, config.dt, config.limits),
        controller,
        make_policy(config),
        Episodes(
            episode_seeds(0, 0, 1), config.steps, config.initial, x0=np.asarray(config.task.start)[None]
        ),
    )
    tracking_return, final_error, _ = episode_return(
        xi_from_outputs(batch.y[0], batch.ydot[0]),
        batch.xi_ref[0],
        xi_from_outputs(batch.final_y[0], batch.final_ydot[0]),
        batch.goal[0],
    )
    return {"return": tracking_return, "final_position_error": final_error}


def compare(
    learned: LinearizingController, log: Log, heldout: pl.DataFrame, tasks: tuple[TaskFile, ...] = ()
) -> Comparison:
    """Score nominal (the log's model), ``learned`` and the oracle (model = plant) on the held-out
    states, on E1 and on ``tasks``."""
    plant, model = plant_of(log), model_of(log)
    controllers = {
        "nominal": LinearizingController(model, learned.config),
        "learned": learned,
        "oracle": LinearizingController(plant, learned.config),
    }
    limits = limits_of(log)
    rows = {k: one_step_loss(c, plant, heldout, log.dt, limits) for k, c in controllers.items()}
    loss = {k: float(np.mean(r)) for k, r in rows.items()}
    episodes = {k: task_episode(c, plant) for k, c in controllers.items()}
    scored = {t.name: {k: task_episode(c, plant, t) for k, c in controllers.items()} for t in tasks}
    return Comparison(
        heldout_loss=loss,
        e1_return={k: e["return"] for k, e in episodes.items()},
        e1_final_error={k: e["final_position_error"] for k, e in episodes.items()},
        tasks=scored,
        heldout_gap_significant=gap_significant(
            rows["nominal"] - rows["oracle"], heldout["episode"].to_numpy()
        ),
    )


def gap_significant(difference: np.ndarray, episode: np.ndarray) -> bool:
    """Whether the nominal − oracle held-out loss gap is more than twice its standard error over the
    held-out episodes (a gap within the noise makes "gap closed" a ratio of noise). One episode: the
    steps' spread stands in for the episodes'."""
    per_episode = pl.DataFrame({"e": episode, "d": difference}).group_by("e").agg(pl.col("d").mean())["d"]
    values = per_episode.to_numpy() if len(per_episode) > 1 else difference
    error = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else np.inf
    return bool(abs(values.mean()) > 2 * error)
