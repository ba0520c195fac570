"""Replay controllers on a planning task (E1 by default) and log each replay as an lfbl MCAP log.

A replay is an ordinary ``lfbl-collect bicycle`` run (one noise-free episode following the task's
plan) with the controller under test, so its log has the same schema as any other and names the
controller in its ``lfbl.run`` metadata (``replayed_controller`` and the correction file's content).
A report run again replaces its replays.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from collectors.collection.tasks import E1, TaskFile
from collectors.plants.bicycle import BicycleParams
from lfbl_data import Log, read_log
from lfbl_data.files import part_path
from lfbl_data.writer import LogWriteError


@dataclass(frozen=True)
class Controller:
    """A controller to replay: a name, the model it believes, and an optional learned correction."""

    name: str
    model: BicycleParams
    correction: Path | None = None


def replay(
    controller: Controller, plant: BicycleParams, policy: str, out_dir: Path, task: TaskFile = E1
) -> Log:
    """One noise-free episode of ``task`` (E1 by default) with ``controller`` following the plan
    ``policy`` (planner = open loop, tracked, receding, receding-tracked), logged to
    ``out_dir/<name>-<policy>.mcap`` (``<task>-<name>-<policy>.mcap`` for another task)."""
    config = dataclasses.replace(
        BicycleCollectConfig(),
        policy=policy,
        episodes=1,
        plant=plant,
        model=controller.model,
        correction=str(controller.correction or ""),
        task=task.task,
        steps=task.steps,
    )
    prefix = "" if task == E1 else f"{task.name}-"
    path = out_dir / f"{prefix}{controller.name}-{policy}.mcap"
    extra = {"replayed_controller": controller.name}
    try:
        collect_bicycle(config, path, progress=False, extra_metadata=extra, overwrite=True)
    except BaseException as err:  # a replay is the report's own, made again next time: leave no .part
        part_path(path).unlink(missing_ok=True)
        if isinstance(err, LogWriteError):
            raise LogWriteError(f"could not write the replay {path} ({err.reason})") from None
        raise
    path.with_suffix(".config.toml").unlink()  # the config is in the replay's metadata
    return read_log(path)
